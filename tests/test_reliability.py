"""Reliability: a run never mixes two models, the writer lock follows the real store, a non-finite
action is an error, a silent hub cannot hang a command."""

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from planted_stores import report_dir

from libero_ivra.cli import main
from libero_ivra.store import STORE_NAME, Store


QUICK_OPENVLA = str(Path(__file__).parent / "fixtures" / "quick-openvla.toml")  # 96 px, 2 settle steps


def _cli(capsys, *args):
    with pytest.raises(SystemExit) as exc:
        main(list(args))
    captured = capsys.readouterr()
    return exc.value.code, captured.out, captured.err


@pytest.fixture
def hash_cache(tmp_path, monkeypatch):
    """A private checkpoint-hash cache (``XDG_CACHE_HOME``)."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    return tmp_path / "cache" / "libero-ivra" / "checkpoint-hashes.json"


# -- 1: a run is tied to its checkpoint's content -------------------------------------------------

def _perturb_weights(folder):
    """Other weights of the same size in the same file (as a retrained checkpoint written in place)."""
    from safetensors.numpy import load_file, save_file

    path = folder / "model.safetensors"
    tensors = load_file(path)
    name = sorted(k for k, v in tensors.items() if v.dtype.kind == "f")[0]
    tensors[name] = tensors[name] + 1
    save_file(tensors, path, metadata={"format": "pt"})


def test_a_changed_checkpoint_folder_is_not_resumed(tmp_path, capsys, hash_cache, tiny_checkpoints):
    ckpt, out = tmp_path / "ckpt", tmp_path / "out"
    shutil.copytree(tiny_checkpoints / "openvla", ckpt)
    run = ["run", "--suite", "goal", "--model", QUICK_OPENVLA, "--checkpoint", str(ckpt), "--tasks", "0",
           "--max-steps", "2", "--out", str(out)]
    main([*run, "--trials", "1"])
    with Store.open(out / STORE_NAME) as store:
        (first,) = store.runs()
    digest = first.fingerprint["checkpoint"]["digest"]
    assert first.fingerprint["checkpoint"]["source"] == str(ckpt.resolve()) and len(digest) == 16
    assert hash_cache.is_file()  # the file hashes are cached

    _perturb_weights(ckpt)
    code, _, err = _cli(capsys, *run, "--trials", "2")
    assert code == 2 and "other checkpoint content" in err and "--fresh" in err and len(err.strip().splitlines()) == 1
    with Store.open(out / STORE_NAME) as store:
        assert [r.run for r in store.runs()] == [first.run] and len(store.episodes(first.run)) == 1

    main([*run, "--trials", "1", "--fresh"])  # one episode is enough to pair with the first run
    with Store.open(out / STORE_NAME) as store:
        runs = store.runs()
    assert len(runs) == 2 and runs[1].fingerprint["checkpoint"]["digest"] != digest
    main(["compare", "--runs", runs[0].run, runs[1].run, "--out", str(out)])
    report = (report_dir(out) / "report.md").read_text()
    assert f"| checkpoint content | {digest} | {runs[1].fingerprint['checkpoint']['digest']} |" in report


def test_folder_hashes_are_reused_until_a_file_changes(tmp_path, hash_cache, monkeypatch):
    from libero_ivra import fingerprint

    folder = tmp_path / "ckpt"
    folder.mkdir()
    (folder / "config.json").write_text("{}")
    (folder / "model.safetensors").write_bytes(b"\0" * 1000)
    (folder / "notes.txt").write_text("not read by the loader")
    patterns = ("*.json", "*.safetensors")
    first = fingerprint.checkpoint_fingerprint(folder, True, patterns)
    assert sorted(first["files"]) == ["config.json", "model.safetensors"]

    read = []
    real_hash = fingerprint._file_hash
    monkeypatch.setattr(fingerprint, "_file_hash", lambda p: read.append(p.name) or real_hash(p))
    (folder / "notes.txt").write_text("edited")
    assert fingerprint.checkpoint_fingerprint(folder, True, patterns) == first and read == []
    with open(folder / "model.safetensors", "r+b") as f:  # same size, other bytes
        f.write(b"\1")
    changed = fingerprint.checkpoint_fingerprint(folder, True, patterns)
    assert read == ["model.safetensors"] and changed["digest"] != first["digest"]


def test_a_hub_snapshot_is_named_by_its_revision_and_blob_hashes(tmp_path):
    from libero_ivra.fingerprint import checkpoint_fingerprint

    snapshot = tmp_path / "snapshots" / ("a" * 40)
    blobs = tmp_path / "blobs"
    snapshot.mkdir(parents=True)
    blobs.mkdir()
    (blobs / "b1").write_text("{}")
    os.symlink("../../blobs/b1", snapshot / "config.json")
    fp = checkpoint_fingerprint(snapshot, False, ("*.json",))
    assert (fp["source"], fp["revision"], fp["files"]) == ("hub", "a" * 40, {"config.json": "b1"})


# -- 2: the writer lock follows a symlinked store -------------------------------------------------

def test_the_writer_lock_follows_a_symlinked_store(tmp_path, capsys):
    real, linked = tmp_path / "real", tmp_path / "linked"
    real.mkdir()
    linked.mkdir()
    Store.open(real / STORE_NAME, create=True).close()
    (linked / STORE_NAME).symlink_to(real / STORE_NAME)
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from pathlib import Path; from libero_ivra.store import writer_lock\n"
         "with writer_lock(Path(sys.argv[1])):\n    print('locked', flush=True); time.sleep(120)", str(real / STORE_NAME)],
        stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(Path(__file__).parent.parent)})
    try:
        assert holder.stdout.readline().strip() == "locked"
        code, _, err = _cli(capsys, "run", "--suite", "goal", "--model", "zero", "--tasks", "0", "--trials", "1",
                            "--max-steps", "1", "--out", str(linked))
    finally:
        holder.kill()
        holder.wait()
    assert code == 2 and f"{linked / STORE_NAME} is being written by pid {holder.pid}" in err
    with Store.open(real / STORE_NAME) as store:
        assert store.runs() == []


# -- 3: a non-finite action or statistic is an error ----------------------------------------------

QUICK_OFT = str(Path(__file__).parent / "fixtures" / "quick-oft.toml")  # 96 px, 2 settle steps


def test_a_nan_head_stores_an_error_episode_and_exits_3(tmp_path, capsys, hash_cache, tiny_checkpoints):
    import torch

    ckpt, out = tmp_path / "ckpt", tmp_path / "out"
    shutil.copytree(tiny_checkpoints / "oft", ckpt)
    (head,) = ckpt.glob("action_head--*_checkpoint.pt")
    torch.save({k: torch.full_like(v, float("nan")) for k, v in torch.load(head, weights_only=True).items()}, head)
    code, _, err = _cli(capsys, "run", "--suite", "goal", "--model", QUICK_OFT, "--checkpoint", str(ckpt),
                        "--tasks", "0", "--trials", "1", "--max-steps", "2", "--out", str(out))
    assert code == 3 and "non-finite action at step 0: dimension 0 is nan" in err
    with Store.open(out / STORE_NAME) as store:
        (run,) = store.runs()
        (ep,) = store.episodes(run.run)
    assert ep.error.startswith("policy: non-finite action at step 0: dimension 0 is nan ([nan, ")
    assert (ep.success, ep.steps) == (False, 0)  # nothing reached the simulator


def test_the_loop_sends_only_finite_actions_to_the_simulator():
    """One slot of a batch turns infinite: its episode is an error, the other goes on."""
    import numpy as np

    from libero_ivra.policies.base import Policy
    from libero_ivra.run.pool import StartResult, StepResult
    from libero_ivra.run.scheduler import evaluate
    from libero_ivra.spec import EpisodeKey

    class HalfBroken(Policy):
        def reset(self, slot, seed):
            pass

        def act(self, slots, frames, instructions):
            return np.array([[0, 0, 0, 0, 0, np.inf if s == 1 else 0, 0] for s in slots], dtype=float)

    class Pool:
        n_slots = 2
        sent = []

        def start(self, assignments, observe):
            return {s: StartResult(frames={}, instruction="x", first_frame_hash=None) for s in assignments}

        def step(self, actions, observe):
            self.sent.append(dict(actions))
            return {s: StepResult(frames={}, done=False) for s in actions}

    done = []
    pool = Pool()
    evaluate(pool, HalfBroken(), [EpisodeKey("libero_goal", 0, 0), EpisodeKey("libero_goal", 0, 1)],
             max_steps=3, base_seed=7, on_episode=done.append)
    by_trial = {r.key.trial: r for r in done}
    assert by_trial[1].error == "policy: non-finite action at step 0: dimension 5 is inf ([0, 0, 0, 0, 0, inf, 0])"
    assert by_trial[0].error is None and by_trial[0].steps == 3
    assert all(np.isfinite(a).all() and set(step) == {0} for step in pool.sent for a in step.values())


@pytest.mark.parametrize("bad, message", [
    (float("nan"), "q99[2] must be a finite number, got nan"),
    ("0.9", "q99[2] must be a finite number, got '0.9'"),
    (True, "q99[2] must be a finite number, got True"),
])
def test_statistics_are_checked_when_loaded(bad, message):
    from libero_ivra.errors import UserError
    from libero_ivra.policies.oft.actions import suite_statistics
    from libero_ivra.policies.prismatic.tiny import TINY_ACTION_STATS

    action = {**TINY_ACTION_STATS, "q99": [*TINY_ACTION_STATS["q99"][:2], bad, *TINY_ACTION_STATS["q99"][3:]]}
    entry = {"action": action, "proprio": {"q01": [0.0] * 8, "q99": [1.0] * 8}}
    with pytest.raises(UserError, match=re.escape(message)):
        suite_statistics({"libero_goal": entry}, "libero_goal")


def test_openvla_statistics_are_checked_when_loaded(tmp_path, capsys, tiny_checkpoints):
    ckpt = tmp_path / "ckpt"
    shutil.copytree(tiny_checkpoints / "openvla", ckpt)
    stats = json.loads((ckpt / "dataset_statistics.json").read_text())
    for entry in stats.values():
        entry["action"]["q01"][0] = float("nan")
    (ckpt / "dataset_statistics.json").write_text(json.dumps(stats))  # json writes NaN, as numpy exports do
    code, _, err = _cli(capsys, "affinity", "--suite", "goal", "--model", "openvla", "--checkpoint", str(ckpt),
                        "--out", str(tmp_path / "a.png"))
    assert code == 2 and "q01[0] must be a finite number, got nan" in err


def test_an_integer_head_tensor_is_refused_at_load(tmp_path):
    import torch

    from libero_ivra.errors import UserError
    from libero_ivra.policies.oft.loading import read_head

    module = torch.nn.Linear(2, 2)
    path = tmp_path / "action_head--0_checkpoint.pt"
    torch.save({"weight": torch.zeros(2, 2, dtype=torch.int64), "bias": torch.zeros(2)}, path)
    with pytest.raises(UserError, match="weight holds int64 values; an OpenVLA-OFT head holds floating-point weights"):
        read_head(path, module)


# -- 4: every hub request has a deadline ----------------------------------------------------------

def _silent_hub(close_after_request: bool):
    """A loopback listener that accepts connections and never answers (or drops them after reading)."""
    server = socket.create_server(("127.0.0.1", 0))
    held = []

    def serve():
        while True:
            try:
                conn, _ = server.accept()
            except OSError:
                return
            held.append(conn)
            if close_after_request:
                conn.recv(65536)
                conn.close()

    threading.Thread(target=serve, daemon=True).start()
    return server, held


@pytest.mark.parametrize("close_after_request, reason", [
    (False, "no answer within 1 s (LIBERO_IVRA_HUB_TIMEOUT_S)"),
    (True, "the connection was closed without an answer"),
])
def test_a_silent_hub_is_one_line_within_the_deadline(tmp_path, close_after_request, reason):
    server, held = _silent_hub(close_after_request)
    env = {k: v for k, v in os.environ.items() if k not in ("HF_HUB_OFFLINE", "HF_ENDPOINT")}
    env.update(HF_ENDPOINT=f"http://127.0.0.1:{server.getsockname()[1]}", HF_HOME=str(tmp_path / "hf"),
               LIBERO_IVRA_HUB_TIMEOUT_S="1", PYTHONPATH=str(Path(__file__).parent.parent))
    try:
        started = time.monotonic()
        done = subprocess.run([sys.executable, "-m", "libero_ivra.cli", "run", "--suite", "goal", "--model", "openvla",
                               "--tasks", "0", "--trials", "1", "--out", str(tmp_path / "out")],
                              capture_output=True, text=True, env=env, timeout=120)
        took = time.monotonic() - started
    finally:
        server.close()
        for conn in held:
            conn.close()
    assert done.returncode == 2, done.stderr
    (line,) = done.stderr.strip().splitlines()
    assert line.startswith("error: checkpoint 'openvla/openvla-7b-finetuned-libero-goal' is not in the Hugging Face cache")
    assert f"cannot be reached ({reason})" in line
    assert took < 60 and not (tmp_path / "out" / STORE_NAME).exists()


@pytest.mark.parametrize("value", ["0", "abc", "nan", "٣"])
def test_a_bad_hub_deadline_is_refused(monkeypatch, value):
    from libero_ivra.errors import UserError
    from libero_ivra.hub import hub_timeout_s

    monkeypatch.setenv("LIBERO_IVRA_HUB_TIMEOUT_S", value)
    with pytest.raises(UserError, match="LIBERO_IVRA_HUB_TIMEOUT_S must be a number of seconds from 0.1 to 3600"):
        hub_timeout_s()


# -- 5: --ray-address auto is probed as what it resolves to ---------------------------------------

@pytest.mark.parametrize("env, message", [
    ({"RAY_ADDRESS": "127.0.0.1:1"},
     "cannot reach the Ray cluster at 127.0.0.1:1 (--ray-address auto, from RAY_ADDRESS): Connection refused"),
    ({"RAY_ADDRESS": "http://127.0.0.1:1"},
     "Ray address must be host:port, ray://host:port or auto, got 'http://127.0.0.1:1' (--ray-address auto, from RAY_ADDRESS)"),
])
def test_ray_address_auto_is_probed_as_what_it_resolves_to(tmp_path, capsys, monkeypatch, env, message):
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    started = time.monotonic()
    code, _, err = _cli(capsys, "run", "--suite", "goal", "--model", "zero", "--tasks", "0", "--trials", "1",
                        "--out", str(tmp_path), "--backend", "ray", "--ray-address", "auto")
    assert code == 2 and err.strip() == f"error: {message}"
    assert time.monotonic() - started < 30 and not (tmp_path / STORE_NAME).exists()


def test_ray_address_auto_follows_the_current_cluster_file(tmp_path, monkeypatch):
    from libero_ivra.run.ray_backend import _resolve_auto

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setenv("RAY_TMPDIR", str(tmp_path))
    assert _resolve_auto() is None
    (tmp_path / "ray").mkdir()
    (tmp_path / "ray" / "ray_current_cluster").write_text("10.0.0.5:6379\n")
    assert _resolve_auto() == ("10.0.0.5:6379", "ray_current_cluster")


def test_a_ray_address_with_another_scheme_names_the_expected_form(tmp_path, capsys):
    code, _, err = _cli(capsys, "run", "--suite", "goal", "--model", "zero", "--tasks", "0", "--trials", "1",
                        "--out", str(tmp_path), "--backend", "ray", "--ray-address", "http://127.0.0.1:1")
    assert code == 2 and "Ray address must be host:port, ray://host:port or auto, got 'http://127.0.0.1:1'" in err


# -- 6: a sweep tells its size at once and caps it ------------------------------------------------

def test_a_huge_sweep_is_refused_at_once_naming_the_cap(tmp_path, capsys):
    lambdas = ",".join(f"{i / 1000:.3f}" for i in range(1001))
    args = ("sweep", "--suite", "goal", "--model", "openvla", "--ivra-lambda", lambdas, "--ivra-layer",
            ",".join(str(i) for i in range(32)), "--ivra-position", "P0,P1,P2", "--out", str(tmp_path))
    started = time.monotonic()
    code, out, err = _cli(capsys, *args)
    assert time.monotonic() - started < 10
    assert out.startswith("sweep: 96096 grid points (32 first layers x 3 positions x 1001 lambdas)")
    assert code == 2 and err.strip() == ("error: the sweep has 96096 grid points (32 first layers x 3 positions x "
                                         "1001 lambdas), over the cap of 1000; narrow an axis, or pass --yes to run it")


def test_yes_runs_a_sweep_over_the_cap(tmp_path, capsys, monkeypatch):
    from libero_ivra.campaigns import sweep

    monkeypatch.setattr(sweep, "MAX_GRID_POINTS", 1)
    code, out, err = _cli(capsys, "sweep", "--suite", "goal", "--model", "openvla", "--ivra-lambda", "0.1,0.2",
                          "--out", str(tmp_path), "--yes")
    assert out.startswith("sweep: 2 grid points (2 lambdas)")
    assert code == 2 and "is not in the Hugging Face cache" in err  # past the cap: the checkpoint is missing


# -- 7: one line where a traceback was ------------------------------------------------------------

@pytest.mark.parametrize("field, value, message", [
    ("num_hidden_layers", "three", "text_config.num_hidden_layers must be a positive integer, got 'three'"),
    ("hidden_size", 1.5, "text_config.hidden_size must be a positive integer, got 1.5"),
])
def test_a_mistyped_checkpoint_config_is_one_line(tmp_path, tiny_checkpoints, field, value, message):
    from libero_ivra.errors import UserError
    from libero_ivra.policies.prismatic.loading import read_config

    ckpt = tmp_path / "ckpt"
    shutil.copytree(tiny_checkpoints / "oft", ckpt)
    config = json.loads((ckpt / "config.json").read_text())
    config["text_config"][field] = value
    (ckpt / "config.json").write_text(json.dumps(config))
    with pytest.raises(UserError, match=re.escape(message)):
        read_config(ckpt)


@pytest.mark.parametrize("extra", [("--effect", "0.1"), ("--effect", "1", "--alpha", "1e-300")])
def test_plan_with_vanishing_numbers_is_one_line(capsys, extra):
    code, _, err = _cli(capsys, "plan", "--discordance", "20", "--suite", "goal", *extra)
    assert code == 2 and "paired episodes; plan for a larger effect" in err and len(err.strip().splitlines()) == 1


def _planted_store(path, sql):
    import sqlite3

    Store.open(path, create=True).close()
    conn = sqlite3.connect(path)
    with conn:
        conn.executescript(sql)
    conn.close()


@pytest.mark.parametrize("sql, message", [
    ("UPDATE meta SET value='abc' WHERE key='version'", "has store schema version 'abc', expected 1"),
    ("DROP TABLE runs", "(no runs table)"),
    ("ALTER TABLE episodes DROP COLUMN video_path", "(table episodes lacks column video_path)"),
    ("INSERT INTO runs VALUES ('r1', 'not json', 'h', 'p', 'q', '{}', 0, NULL)", "run 'r1' in"),
])
@pytest.mark.parametrize("command", ["results", "run"])
def test_a_damaged_store_is_one_line(tmp_path, capsys, sql, message, command):
    _planted_store(tmp_path / STORE_NAME, sql)
    args = (["results", str(tmp_path)] if command == "results" else
            ["run", "--suite", "goal", "--model", "zero", "--tasks", "0", "--trials", "1", "--max-steps", "1",
             "--out", str(tmp_path)])
    if command == "run" and sql.startswith("INSERT"):  # the run must be the one this spec resumes
        from libero_ivra.spec import build_spec

        spec_hash = build_spec(suite="goal", model="zero", tasks=(0,), trials=1, max_steps=1).spec_hash
        _planted_store(tmp_path / STORE_NAME, f"UPDATE runs SET spec_hash='{spec_hash}'")
    code, _, err = _cli(capsys, *args)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1


# -- 8: values refused when given -----------------------------------------------------------------

RUN_ZERO = ("run", "--suite", "goal", "--model", "zero", "--tasks", "0", "--trials", "1", "--max-steps", "1")


@pytest.mark.parametrize("args, env, message", [
    (("--workers", "٣"), {}, "workers must be a positive integer or 'auto', got '٣'"),
    ((), {"LIBERO_IVRA_WORKER_TIMEOUT_S": "٣"}, "LIBERO_IVRA_WORKER_TIMEOUT_S must be a number of seconds"),
    (("--trials", "٣"), {}, "Invalid value for '--trials'"),
    (("--max-steps", "٣"), {}, "Invalid value for '--max-steps'"),
    (("--video", "٣"), {}, "Invalid value for '--video'"),
    (("--out", ""), {}, "--out must name a folder"),
    (("--out=",), {}, "--out must name a folder"),
])
def test_bad_values_are_refused_before_anything_runs(tmp_path, capsys, monkeypatch, args, env, message):
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    monkeypatch.chdir(tmp_path)
    out = () if any(a.startswith("--out") for a in args) else ("--out", str(tmp_path / "out"))
    code, _, err = _cli(capsys, *RUN_ZERO[:7], *(() if "--trials" in args else ("--trials", "1")),
                        *(() if "--max-steps" in args else ("--max-steps", "1")), *args, *out)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []  # nothing written, the current folder included


def test_an_empty_ivra_source_is_refused(tmp_path, capsys):
    code, _, err = _cli(capsys, *RUN_ZERO, "--ivra", "--ivra-source", "", "--out", str(tmp_path / "out"))
    assert code == 2 and "--ivra-source must name the affinity features (e.g. dino:-2), got ''" in err


def test_a_plumbing_preset_with_unknown_numerics_is_refused(tmp_path, capsys):
    preset = tmp_path / "z.toml"
    preset.write_text((Path(__file__).parent / "fixtures" / "quick-random.toml").read_text()
                      .replace('kind = "random"', 'kind = "zero"') + '\n[model]\nnumerics = "weird"\n')
    code, _, err = _cli(capsys, "run", "--suite", "goal", "--model", str(preset), "--tasks", "0", "--trials", "1",
                        "--out", str(tmp_path / "out"))
    assert code == 2 and "numerics must be strict or fast, got 'weird'" in err


@pytest.mark.parametrize("line, message", [
    ('suites = ["goal", "goal"]', "'suites' lists 'goal' more than once"),
    ('suites = ["goal"]\n[regression]\nfail_on_drift = "no"', "fail_on_drift must be true or false, got 'no'"),
])
def test_nightly_config_values_are_checked(tmp_path, line, message):
    from libero_ivra.campaigns.nightly import load_config
    from libero_ivra.errors import UserError

    cfg = tmp_path / "nightly.toml"
    cfg.write_text(f'models = ["zero"]\n{line}\n')
    with pytest.raises(UserError, match=re.escape(message)):
        load_config(cfg, tmp_path / "store")


# -- 9: smaller ----------------------------------------------------------------------------------

def test_an_error_before_the_first_episode_prints_nothing_on_stdout(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    code, out, err = _cli(capsys, *RUN_ZERO, "--out", str(blocker / "sub"))
    assert code == 2 and err.startswith("error: cannot create output folder") and out == ""


def test_a_pickled_head_is_one_plain_line_without_the_weights_only_advice(tmp_path):
    import torch

    from libero_ivra.errors import UserError
    from libero_ivra.policies.oft.loading import read_head

    path = tmp_path / "action_head--0_checkpoint.pt"
    torch.save({"weight": os.system}, path)  # a pickle that would call a function
    with pytest.raises(UserError) as exc:
        read_head(path, torch.nn.Linear(2, 2))
    text = str(exc.value)
    assert text.startswith(f"could not read {path.name}: it holds objects other than tensors, which are never unpickled")
    assert "\x1b" not in text and "weights_only" not in text and "\n" not in text and len(text) < 300


@pytest.mark.parametrize("content", [b"", None])
def test_a_store_file_without_episodes_says_nothing_is_stored(tmp_path, content):
    import sqlite3

    from libero_ivra.store import stored_text

    path = tmp_path / STORE_NAME
    if content is None:
        sqlite3.connect(path).execute("CREATE TABLE t (x)").connection.close()  # SQLite, but no episodes table
    else:
        path.write_bytes(content)
    assert stored_text(path, ["goal-zero-1234"]) == ""


def test_report_md_escapes_html_from_paths(tmp_path):
    import sys as _sys

    _sys.path.insert(0, str(Path(__file__).parent))
    from planted_stores import add_run, open_store, spec

    from libero_ivra.report.compare import compare
    from libero_ivra.report.writer import write_comparison

    ckpt = tmp_path / "<img src=x onerror=alert(1)>"
    ckpt.mkdir()
    store = open_store(tmp_path)
    a = add_run(store, spec(model="openvla", checkpoint=str(ckpt)), lambda k: True)
    b = add_run(store, spec(model="openvla", checkpoint=str(ckpt), ivra=True), lambda k: k.trial % 2 == 0)
    write_comparison(tmp_path / "report", tmp_path / STORE_NAME, compare(store, [(a, b)]))
    md = (tmp_path / "report" / "report.md").read_text()
    assert "<img" not in md and "&lt;img src=x onerror=alert(1)&gt;" in md


def test_compare_runs_leaves_error_episodes_out_and_says_so(tmp_path, capsys):
    import sys as _sys

    _sys.path.insert(0, str(Path(__file__).parent))
    from planted_stores import add_run, open_store, spec

    store = open_store(tmp_path)
    a = add_run(store, spec(), lambda k: True)
    b = add_run(store, spec(ivra=True), lambda k: k.trial != 0,
                error=lambda k: "policy: RuntimeError: boom" if k.trial == 0 else None)
    store.close()
    main(["compare", "--runs", a, b, "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert f"goal: 2 paired episodes left out: they ended with an error in {a} or {b}" in " ".join(out.split())
    report = json.loads((report_dir(tmp_path) / "report.json").read_text())
    (suite,) = report["comparison"]["suites"] if "comparison" in report else report["suites"]
    assert suite["errors_left_out"] == 2 and suite["pooled"]["episodes"] == 18  # 2 tasks x 10 trials, trial 0 left out


def test_results_reads_a_store_on_a_read_only_mount(tmp_path, capsys, monkeypatch):
    """The mount is simulated (statvfs's read-only flag): the store opens immutable, writing nothing beside it."""
    import sys as _sys

    _sys.path.insert(0, str(Path(__file__).parent))
    from planted_stores import add_run, open_store, spec

    from libero_ivra import store as store_module

    st = open_store(tmp_path)
    run = add_run(st, spec(), lambda k: True)
    st.close()
    before = sorted(p.name for p in tmp_path.iterdir())
    opened = []
    real_connect = store_module.sqlite3.connect
    monkeypatch.setattr(store_module, "_on_read_only_mount", lambda folder: True)
    monkeypatch.setattr(store_module.sqlite3, "connect", lambda *a, **k: opened.append(a[0]) or real_connect(*a, **k))
    main(["results", str(tmp_path)])
    assert run in capsys.readouterr().out
    assert opened and all(str(uri).endswith("?immutable=1") for uri in opened)
    assert sorted(p.name for p in tmp_path.iterdir()) == before
