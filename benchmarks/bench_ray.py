"""Ray backend throughput: zero-policy episodes per hour on one node, two nodes, and two nodes with one slowed 3x.

Each layout is a multi-node cluster on this host (``ray.cluster_utils.Cluster``: a head without
CPUs, so it runs no actor, and worker nodes of one CPU each, every one its own raylet), on
127.0.0.1 only, joined with ``--ray-address`` as a cluster operator's nightly job would; one actor
per node with one simulator worker. The slowed node runs its plumbing policy with
``LIBERO_IVRA_PLUMBING_SLOWDOWN=3`` (each step takes three times as long: a busier GPU or a
throttled host). Every layout runs the same keys (LIBERO-Goal task 0, the first
``BENCH_RAY_EPISODES`` trials, ``BENCH_RAY_STEPS`` policy steps: the zero policy never succeeds,
so every episode runs to its limit), and their records must be identical.

Episodes per hour, three ways: warm (the targets: from the moment every node has finished its
first episode, which built the task's env in its worker, to the last episode's end, so the tail
of a slow node counts and the one-off start-up does not, as in a long nightly), over the
episodes' span (first start to last end, env builds included) and over the whole command
(cluster join and actor start-up included). Targets (issue figures): two nodes >= 1.6x one
node; with one node slowed 3x >= 1.25x (ideal 4/3 = 1.33x; static shards, as before, gave
0.67x, the slow half finishing last).

    .venv/bin/python benchmarks/bench_ray.py                                        # CPU-bound, about 8 min
    BENCH_RAY_PACE=4 BENCH_RAY_STEPS=40 .venv/bin/python benchmarks/bench_ray.py    # policy-bound
"""

from __future__ import annotations

import os
import platform
import sqlite3
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # this process's Ray binds to 127.0.0.1

from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from libero_ivra.options import ExecutionOptions  # noqa: E402
from libero_ivra.policies.plumbing import SLOWDOWN_ENV  # noqa: E402
from libero_ivra.run.runner import execute  # noqa: E402
from libero_ivra.sim.rendering import configure_headless  # noqa: E402
from libero_ivra.spec import build_spec  # noqa: E402
from libero_ivra.store import STORE_NAME, Store  # noqa: E402

EPISODES = int(os.environ.get("BENCH_RAY_EPISODES", "16"))
STEPS = int(os.environ.get("BENCH_RAY_STEPS", "150"))
#: Every node's plumbing policy paced this many times slower (1: none). Above 1 the policy call
#: dominates each step, as on GPU nodes, and the nodes need a fraction of a CPU each: how to see the
#: scheduling on a machine whose cores are shared with other work.
PACE = float(os.environ.get("BENCH_RAY_PACE", "1"))
SLOW = 3.0
LAYOUTS = {  # name -> the environment of each worker node (one CPU each)
    "1 node": [{SLOWDOWN_ENV: f"{PACE:g}"}],
    "2 nodes": [{SLOWDOWN_ENV: f"{PACE:g}"}, {SLOWDOWN_ENV: f"{PACE:g}"}],
    "2 nodes, one slowed 3x": [{SLOWDOWN_ENV: f"{PACE:g}"}, {SLOWDOWN_ENV: f"{PACE * SLOW:g}"}],
}
TARGETS = {"2 nodes": 1.6, "2 nodes, one slowed 3x": 1.25}


def measure(spec, nodes: list[dict[str, str]], out: Path) -> dict:
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True,
                      head_node_args={"num_cpus": 0, "include_dashboard": False, "dashboard_host": "127.0.0.1"})
    try:
        ids = [cluster.add_node(num_cpus=1, env_vars=env).node_id for env in nodes]
        cluster.wait_for_nodes()
        started = time.monotonic()
        run, _ = execute(spec, out, ExecutionOptions(workers=1, backend="ray", ray_address=cluster.address,
                                                     ray_actors=len(nodes)))
        command_s = time.monotonic() - started
    finally:
        cluster.shutdown()
    with Store.open(out / STORE_NAME) as store:
        rows = store.episodes(run)
        per_node = Counter(n.node_id for n in store.episode_nodes(run).values())
    conn = sqlite3.connect(f"file:{out / STORE_NAME}?mode=ro", uri=True)
    try:  # commit times (the driver's clock), which the store keeps but does not return
        finished = dict(conn.execute("SELECT trial, finished_at FROM episodes WHERE run=?", (run,)))
    finally:
        conn.close()
    assert len(rows) == EPISODES and not any(r.error for r in rows), [r.error for r in rows if r.error]
    nodes = store_nodes(out, run)
    ends = sorted(finished.values())
    span = ends[-1] - min(finished[r.trial] - r.wall_s for r in rows)
    # Warm: from the moment every node has finished its first episode (which built the task's env in
    # its worker, a cost a long nightly pays once per task and worker) to the last end, the tail included.
    warm_from = max(min(finished[k.trial] for k, n in nodes.items() if n == node) for node in set(nodes.values()))
    warm = [t for t in ends if t > warm_from]
    return {"records": {r.key: (r.success, r.steps, r.action_digest, r.first_frame_hash) for r in rows},
            "span_s": span, "warm_s": ends[-1] - warm_from, "warm_n": len(warm), "command_s": command_s,
            "per_node": [per_node.get(i, 0) for i in ids]}


def store_nodes(out: Path, run: str) -> dict:
    with Store.open(out / STORE_NAME) as store:
        return {k: n.node_id for k, n in store.episode_nodes(run).items()}


def main() -> None:
    configure_headless()
    console = Console()
    spec = build_spec(suite="goal", model="zero", tasks=(0,), trials=EPISODES, max_steps=STEPS)
    load = os.getloadavg()[0]
    results = {}
    with tempfile.TemporaryDirectory(prefix="bench-ray-") as tmp:
        for name, nodes in LAYOUTS.items():
            console.print(f"{name}: {EPISODES} episodes of {STEPS} steps ...")
            results[name] = measure(spec, nodes, Path(tmp) / name.replace(" ", "_").replace(",", ""))
    base = results["1 node"]
    same = all(r["records"] == base["records"] for r in results.values())
    paced = f", every policy call paced {PACE:g}x" if PACE != 1 else ""
    table = Table(title=f"zero policy{paced}, LIBERO-Goal task 0, {EPISODES} episodes x {STEPS} steps, "
                        "one actor per node")
    for col in ("layout", "episodes per node", "warm episodes/h", "vs 1 node", "target", "span episodes/h",
                "vs 1 node", "command s", "command episodes/h", "vs 1 node"):
        table.add_column(col, justify="left" if col in ("layout", "episodes per node") else "right")
    failed = []
    rates = {name: (r["warm_n"] * 3600 / r["warm_s"], EPISODES * 3600 / r["span_s"], EPISODES * 3600 / r["command_s"])
             for name, r in results.items()}
    for name, r in results.items():
        (warm, span, command), (warm1, span1, command1) = rates[name], rates["1 node"]
        target = TARGETS.get(name)
        verdict = "" if target is None else f">= {target:.2f} {'ok' if warm / warm1 >= target else 'MISSED'}"
        if target is not None and warm / warm1 < target:
            failed.append(name)
        table.add_row(name, " / ".join(map(str, r["per_node"])), f"{warm:.0f}", f"{warm / warm1:.2f}x", verdict,
                      f"{span:.0f}", f"{span / span1:.2f}x", f"{r['command_s']:.1f}", f"{command:.0f}",
                      f"{command / command1:.2f}x")
    console.print(table)
    console.print(f"records identical across layouts: {same}; machine: {platform.machine()}, "
                  f"{os.cpu_count()} CPUs, load average {load:.1f} at the start, {os.getloadavg()[0]:.1f} at the end")
    if not same or failed:
        sys.exit(1)


if __name__ == "__main__":
    main()
