"""A run with a server: the same episodes as the local run, the server killed mid-run (errors,
then a resume reruns them), resuming against another model refused, an unreachable server refused
before anything is stored. Tiny SmolVLA on LIBERO-Goal task 0, served from a process of its own."""

import subprocess
import sys
import time

import pytest
from planted_stores import episode_records

from libero_ivra.errors import UserError
from libero_ivra.options import ExecutionOptions
from libero_ivra.run.runner import execute
from libero_ivra.spec import build_spec
from libero_ivra.store import STORE_NAME

SERVE = """
import asyncio, sys, torch
torch.set_num_threads(1)
from libero_ivra.serving.hosting import policy_server
from libero_ivra.spec import build_spec
spec = build_spec(suite="goal", model="smolvla", tasks=(0,), trials=1, checkpoint=sys.argv[1])
server = policy_server(spec, port=0, batch_size=2, max_wait_ms=20)
asyncio.run(server.run(ready=lambda port: print(port, flush=True)))
"""
ONE_WORKER = ExecutionOptions(workers=1, batch_size=1)


class Served:
    def __init__(self, checkpoint):
        self.proc = subprocess.Popen([sys.executable, "-c", SERVE, str(checkpoint)], stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        assert line.strip().isdigit(), f"the server did not start (exit {self.proc.poll()})"
        self.url = f"ws://127.0.0.1:{int(line)}"

    def kill(self):
        self.proc.kill()
        self.proc.wait(10)


def spec_for(trials, server=None, checkpoint=None):
    return build_spec(suite="goal", model="smolvla", tasks=(0,), trials=trials, max_steps=11,
                      checkpoint=None if server else str(checkpoint), server=server)


@pytest.fixture(scope="module")
def local(tiny_checkpoints, tmp_path_factory, torch_one_thread):
    out = tmp_path_factory.mktemp("local")
    run, _ = execute(spec_for(2, checkpoint=tiny_checkpoints / "smolvla"), out, ONE_WORKER)
    return episode_records(out, run)


def test_served_run_matches_local_survives_a_lost_server_and_keeps_its_model(local, tiny_checkpoints, tmp_path,
                                                                                  tmp_path_factory):
    first = Served(tiny_checkpoints / "smolvla")
    stored = []

    def lose_after_first(rec):
        stored.append(rec)
        if len(stored) == 1:
            first.kill()

    try:
        run, _ = execute(spec_for(2, first.url), tmp_path, ONE_WORKER, on_episode=lose_after_first)
    finally:
        first.kill()
    records = episode_records(tmp_path, run)
    (k0, ok), (k1, lost) = sorted(records.items())
    assert ok == local[k0]
    assert lost[5].startswith("policy: ServerError: lost the server at ws://127.0.0.1:") and not lost[0], lost

    again = Served(tiny_checkpoints / "smolvla")  # another process, another port, the same model
    try:
        rerun, todo = execute(spec_for(2, again.url), tmp_path, ONE_WORKER)
    finally:
        again.kill()
    assert rerun == run and todo.todo == [k1]
    assert episode_records(tmp_path, run) == local  # bit-identical action digests, seeds, first frames
    assert local[k0][2] != local[k1][2]  # the two episodes differ, so the equality means something

    from libero_ivra.policies import smolvla

    other = smolvla.make_tiny_checkpoint(tmp_path_factory.mktemp("other") / "smolvla", seed=1)
    foreign = Served(other)
    try:
        with pytest.raises(UserError, match=f"run {run} was recorded against a server serving another model.*--fresh"):
            execute(spec_for(3, foreign.url), tmp_path, ONE_WORKER)
    finally:
        foreign.kill()


def test_unreachable_server_stores_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv("LIBERO_IVRA_SERVER_TIMEOUT_S", "1")
    started = time.monotonic()
    with pytest.raises(UserError, match="cannot reach the policy server at ws://127.0.0.1:9 within 1 s"):
        execute(spec_for(1, "ws://127.0.0.1:9"), tmp_path, ONE_WORKER)
    assert time.monotonic() - started < 5 and not (tmp_path / STORE_NAME).exists()
    with pytest.raises(UserError, match="with --server the server loads its own"):
        build_spec(suite="goal", model="smolvla", tasks=(0,), trials=1, checkpoint="/tmp", server="ws://127.0.0.1:9")
