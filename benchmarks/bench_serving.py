"""Policies over the network: what a policy server costs, measured side by side in one run.

- The protocol's own cost per request for two 256x256 frames (agentview and wrist, with the
  8-D robot state): the round trip of the project's request form to a server whose policy does
  no work (the ``zero`` plumbing policy), the server's own time subtracted, and its parts: msgpack
  encoding and decoding of the request alone. Target: at most 2 ms.
- Episodes per hour of tiny SmolVLA on LIBERO-Goal task 0 with 2 simulator workers: the policy
  in the runner's process (in-process batching, batch 2) against the same run sending its policy
  steps to one server (batch 2, in a process of its own), and two runs of 1 worker each as two
  concurrent clients of one server that batches across them. Target: served at least 0.9x.

    python benchmarks/bench_serving.py   # BENCH_SERVING_TRIALS=4 BENCH_SERVING_STEPS=40

Every policy computation runs on one CPU thread (``torch.set_num_threads(1)`` here and in the
server), so the comparison is of the plumbing, not of thread counts. Timings on a shared machine
are noisy: quote the ratios, taken within one run.
"""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from libero_ivra.options import ExecutionOptions  # noqa: E402
from libero_ivra.run.runner import execute  # noqa: E402
from libero_ivra.serving import msgpack_numpy  # noqa: E402
from libero_ivra.serving.client import Connection  # noqa: E402
from libero_ivra.serving.protocol import Item, read_chunks, request  # noqa: E402
from libero_ivra.spec import build_spec  # noqa: E402

TRIALS = int(os.environ.get("BENCH_SERVING_TRIALS", "4"))
STEPS = int(os.environ.get("BENCH_SERVING_STEPS", "40"))
REQUESTS = 300
TWO_FRAMES = """name = "zero-two-frames"
kind = "zero"
[protocol]
image_size = 256
cameras = ["agentview", "robot0_eye_in_hand"]
state = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
rotate_180 = true
wait_steps = 10
wait_action = [0, 0, 0, 0, 0, 0, -1]
"""
SERVE = """
import asyncio, sys, torch
torch.set_num_threads(1)
from libero_ivra.serving.hosting import policy_server
from libero_ivra.spec import build_spec
spec = build_spec(suite="goal", model=sys.argv[1], tasks=(0,), trials=1, checkpoint=sys.argv[2] or None)
server = policy_server(spec, port=0, batch_size=int(sys.argv[3]), max_wait_ms=float(sys.argv[4]))
asyncio.run(server.run(ready=lambda port: print(port, flush=True)))
"""


class Served:
    """A policy server in a process of its own."""

    def __init__(self, model: str, checkpoint: str = "", batch: int = 1, wait_ms: float = 0.0) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", SERVE, model, checkpoint, str(batch), str(wait_ms)],
                                     stdout=subprocess.PIPE, text=True)
        self.url = f"ws://127.0.0.1:{int(self.proc.stdout.readline())}"

    def __enter__(self) -> "Served":
        return self

    def __exit__(self, *exc: object) -> None:
        self.proc.kill()
        self.proc.wait(10)


def two_frames() -> dict:
    rng = np.random.default_rng(0)
    return {"agentview": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
            "robot0_eye_in_hand": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
            "robot0_eef_pos": rng.normal(size=3), "robot0_eef_quat": np.array([0.0, 0.0, 0.0, 1.0]),
            "robot0_gripper_qpos": rng.normal(size=2)}


def protocol_cost(preset: Path) -> dict[str, float]:
    """Median ms per request: round trip minus the server's time, and encoding / decoding alone."""
    message = request([Item(0, 1, 0, "put the bowl on the plate", two_frames())])
    encoded = msgpack_numpy.packb(message)
    encode = [_ms(lambda: msgpack_numpy.packb(message)) for _ in range(REQUESTS)]
    decode = [_ms(lambda: msgpack_numpy.unpackb(encoded)) for _ in range(REQUESTS)]
    with Served(str(preset)) as server:
        connection = Connection(server.url)
        own, trips = [], []
        for step in range(REQUESTS):
            started = time.perf_counter()
            reply = connection.infer(request([Item(0, 1, step, "put the bowl on the plate", two_frames())]))
            trips.append((time.perf_counter() - started) * 1000)
            read_chunks(reply, 1)
            own.append(reply["server_timing"]["infer_ms"])
        connection.close()
    return {"request_bytes": len(encoded), "round_trip_ms": statistics.median(trips),
            "server_infer_ms": statistics.median(own),
            "protocol_ms": statistics.median(t - o for t, o in zip(trips, own)),
            "encode_ms": statistics.median(encode), "decode_ms": statistics.median(decode)}


def _ms(fn) -> float:
    started = time.perf_counter()
    fn()
    return (time.perf_counter() - started) * 1000


def episodes_per_hour(checkpoint: Path, out: Path) -> dict[str, float]:
    def spec(server: str | None = None, trials: int = TRIALS):
        return build_spec(suite="goal", model="smolvla", tasks=(0,), trials=trials, max_steps=STEPS,
                          checkpoint=None if server else str(checkpoint), server=server)

    def timed(name: str, s, options: ExecutionOptions) -> float:
        started = time.monotonic()
        execute(s, out / name, options, fresh=True)
        return TRIALS * 3600 / (time.monotonic() - started)

    two = ExecutionOptions(workers=2, batch_size=2)
    result = {"in_process": timed("local", spec(), two)}
    with Served("smolvla", str(checkpoint), batch=2, wait_ms=5) as server:
        result["served"] = timed("served", spec(server.url), two)
        one = ExecutionOptions(workers=1, batch_size=1)
        half = max(1, TRIALS // 2)
        started = time.monotonic()
        runs = [threading.Thread(target=execute, args=(spec(server.url, half), out / f"client{i}", one),
                                 kwargs={"fresh": True}) for i in range(2)]
        for r in runs:
            r.start()
        for r in runs:
            r.join()
        result["two_clients"] = 2 * half * 3600 / (time.monotonic() - started)
    return result


def main() -> None:
    import torch

    torch.set_num_threads(1)
    from libero_ivra.policies import smolvla

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        preset = root / "zero-two-frames.toml"
        preset.write_text(TWO_FRAMES)
        cost = protocol_cost(preset)
        checkpoint = smolvla.make_tiny_checkpoint(root / "smolvla", seed=0)
        rates = episodes_per_hour(checkpoint, root)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
          f"{TRIALS} episodes of {STEPS} steps, tiny SmolVLA, LIBERO-Goal task 0")
    print(f"protocol per request, two 256x256 frames ({cost['request_bytes'] / 1e3:.0f} kB): "
          f"{cost['protocol_ms']:.2f} ms (round trip {cost['round_trip_ms']:.2f} ms, server {cost['server_infer_ms']:.2f} ms; "
          f"encode {cost['encode_ms']:.3f} ms, decode {cost['decode_ms']:.3f} ms)")
    base = rates["in_process"]
    print(f"episodes/hour: in-process batch 2: {base:.0f}; served (one run, 2 workers): {rates['served']:.0f} "
          f"({rates['served'] / base:.2f}x); served to 2 concurrent runs of 1 worker: {rates['two_clients']:.0f} "
          f"({rates['two_clients'] / base:.2f}x)")


if __name__ == "__main__":
    main()
