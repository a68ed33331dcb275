"""A missing checkpoint is the first and only line of every command that builds a policy, before
anything runs; an unreachable hub costs one failed request, then the command goes on offline.

Each command runs in its own process, as a user starts it, with an empty Hugging Face cache;
``HF_HUB_OFFLINE`` (which conftest.py sets for the suite) is removed where the hub is to be asked,
at an endpoint on the loopback interface that refuses connections or answers 503.
"""

from __future__ import annotations

import http.server
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from planted_stores import add_run, open_store

from libero_ivra.kinds import REMOTE_KIND
from libero_ivra.policies import CHECKPOINT_FILES
from libero_ivra.presets import PLUMBING_KINDS, load_policy_preset, policy_names
from libero_ivra.spec import build_spec

OFFLINE = "HF_HUB_OFFLINE=1"
UNREACHABLE = "closed port"
GOING_OFFLINE = "; going on offline: only files already in the Hugging Face cache are used"


def closed_port() -> int:
    """A loopback port nothing listens on (connections are refused at once)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cli(tmp_path: Path, hub: str, *args: str) -> subprocess.CompletedProcess:
    """``libero-ivra ARGS`` in a fresh process with an empty Hugging Face cache; ``hub`` is OFFLINE,
    UNREACHABLE or the URL of an endpoint."""
    env = {k: v for k, v in os.environ.items() if k != "HF_HUB_OFFLINE"}
    env["HF_HOME"] = str(tmp_path / "hf-home")
    if hub == OFFLINE:
        env["HF_HUB_OFFLINE"] = "1"
    else:
        env["HF_ENDPOINT"] = f"http://127.0.0.1:{closed_port()}" if hub == UNREACHABLE else hub
    return subprocess.run([sys.executable, "-m", "libero_ivra.cli", *args], capture_output=True, text=True,
                          env=env, stdin=subprocess.DEVNULL, timeout=300)


def _nightly_config(tmp_path: Path) -> str:
    path = tmp_path / "nightly.toml"
    path.write_text('suites = ["goal"]\nmodels = ["flower"]\ntasks = [0]\ntrials = 1\nmax_steps = 5\n')
    return str(path)


# Every command that builds a policy, for a checkpoint that is neither cached nor fetchable.
COMMANDS = {
    "run": (OFFLINE, "mbreuss/flower_libero_goal",
            lambda t: ["run", "--suite", "goal", "--model", "flower", "--tasks", "0", "--trials", "1", "--out", str(t / "out")]),
    "run, unreachable hub": (UNREACHABLE, "mbreuss/flower_libero_goal",
                             lambda t: ["run", "--suite", "goal", "--model", "flower", "--out", str(t / "out")]),
    "compare": (OFFLINE, "openvla/openvla-7b-finetuned-libero-goal",
                lambda t: ["compare", "--suite", "goal", "--model", "openvla", "--tasks", "0", "--trials", "1",
                           "--out", str(t / "out")]),
    "sweep": (UNREACHABLE, "openvla/openvla-7b-finetuned-libero-spatial",
              lambda t: ["sweep", "--suite", "spatial", "--model", "openvla", "--tasks", "0", "--trials", "1",
                         "--out", str(t / "out")]),
    "nightly": (OFFLINE, "mbreuss/flower_libero_goal",
                lambda t: ["nightly", "--config", _nightly_config(t), "--store", str(t / "out")]),
    "run smolvla": (OFFLINE, "HuggingFaceVLA/smolvla_libero",
                    lambda t: ["run", "--suite", "goal", "--model", "smolvla", "--out", str(t / "out")]),
    "run pi05": (OFFLINE, "lerobot/pi05_libero_finetuned",
                 lambda t: ["run", "--suite", "goal", "--model", "pi05", "--tasks", "0", "--trials", "1",
                            "--out", str(t / "out")]),
    "affinity": (UNREACHABLE, "mbreuss/flower_libero_goal",
                 lambda t: ["affinity", "--model", "flower", "--suite", "goal", "--out", str(t / "out" / "fig.png")]),
}


@pytest.mark.parametrize("command", COMMANDS)
def test_a_missing_checkpoint_is_the_first_and_only_line(tmp_path, command):
    hub, checkpoint, args = COMMANDS[command]
    argv = args(tmp_path)
    done = cli(tmp_path, hub, *argv)
    # A sweep says its grid size first, before it builds a spec (a large grid takes a while to build).
    assert done.returncode == 2 and done.stdout == ("sweep: 1 grid point\n" if command == "sweep" else "")
    (line,) = done.stderr.splitlines()  # no hub client retries, no <Flow> fallback before it
    assert line.startswith(f"error: checkpoint {checkpoint!r} is not in the Hugging Face cache")
    if hub == OFFLINE:
        assert "and HF_HUB_OFFLINE is set; download it once online or pass a local folder" in line
    else:
        assert "and the Hugging Face hub (http://127.0.0.1:" in line and "cannot be reached" in line
    kind = argv[argv.index("--model") + 1] if "--model" in argv else "flower"  # the nightly config runs FLOWER
    # Both ways out: a checkpoint, or a tiny one.
    assert line.endswith(f"(--checkpoint DIR); without weights: libero-ivra make-tiny {kind} tiny/{kind}, "
                         f"then --checkpoint tiny/{kind}")
    assert not (tmp_path / "out").exists()  # nothing started, nothing written


@pytest.fixture
def planted_flower_pair(tmp_path) -> tuple[Path, Path]:
    """A store whose FLOWER A/B pair on goal task 0 is complete, so ``compare`` only resolves its specs:
    the checkpoint (a local folder) and the ``<Flow>`` source (on the hub, not cached)."""
    checkpoint, out = tmp_path / "checkpoint", tmp_path / "out"
    checkpoint.mkdir()
    common = dict(suite="goal", model="flower", checkpoint=str(checkpoint), tasks=(0,), trials=2, max_steps=5,
                  flow_embedding_source="checkpoint")  # what an unreachable <Flow> source falls back to
    with open_store(out) as store:
        for ivra in (False, True):
            add_run(store, build_spec(**common, ivra=ivra), lambda k: k.trial == 0)
    return checkpoint, out


def _compare(tmp_path: Path, hub: str, checkpoint: Path, out: Path) -> subprocess.CompletedProcess:
    return cli(tmp_path, hub, "compare", "--suite", "goal", "--model", "flower", "--checkpoint", str(checkpoint),
               "--tasks", "0", "--trials", "2", "--max-steps", "5", "--out", str(out))


def test_an_unreachable_hub_is_said_once_and_the_command_goes_on_offline(tmp_path, planted_flower_pair):
    done = _compare(tmp_path, UNREACHABLE, *planted_flower_pair)
    assert done.returncode == 0, done.stderr
    notice, *fallbacks = done.stderr.splitlines()
    assert notice.startswith("the Hugging Face hub (http://127.0.0.1:") and notice.endswith(GOING_OFFLINE)
    assert "Connection refused" in notice
    # A and B each look up the <Flow> table: one request found the hub unreachable, the second made none;
    # the fallback is said once.
    assert fallbacks == ["<Flow> embedding: microsoft/Florence-2-large is not in the Hugging Face cache; "
                         "using the mean of the checkpoint's own embedding rows instead"]
    assert "goal" in done.stdout and "report:" in done.stdout


class _Down(http.server.BaseHTTPRequestHandler):
    """A hub that is down: every request gets 503, and is counted."""

    requests: list[str] = []

    def _answer(self) -> None:
        self.requests.append(f"{self.command} {self.path}")
        self.send_response(503)
        self.send_header("Content-Length", "0")
        self.end_headers()

    do_GET = do_HEAD = _answer

    def log_message(self, *args) -> None:
        pass


def test_the_first_failed_request_is_the_only_one(tmp_path, planted_flower_pair):
    _Down.requests.clear()
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Down)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        done = _compare(tmp_path, f"http://127.0.0.1:{server.server_address[1]}", *planted_flower_pair)
    finally:
        server.shutdown()
        server.server_close()
    assert done.returncode == 0, done.stderr
    # No retries, and no request for the second <Flow> lookup (the client's own daily registry fetch aside).
    florence = [r for r in _Down.requests if "Florence-2-large" in r]
    assert len(florence) == 1, florence
    assert "503" in done.stderr.splitlines()[0] and done.stderr.splitlines()[0].endswith(GOING_OFFLINE)


def test_every_model_preset_declares_the_files_its_checkpoints_need():
    """Checkpoints resolve before any model code is imported, from this declaration alone (the plumbing
    policies and the presets of foreign servers load none)."""
    kinds = {load_policy_preset(name).kind for name in policy_names()} - set(PLUMBING_KINDS) - {REMOTE_KIND}
    assert kinds and kinds <= set(CHECKPOINT_FILES)
