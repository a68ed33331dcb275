"""Check the fast reset against LIBERO's hard reset on every task of every suite (docs/scale.md, "Resets").

    python benchmarks/check_resets.py [--suites goal,goal_swap,...] [--tasks 0,8] [--presets openvla,flower]
                                      [--hard] [--leave-out all|PIECE,...] [--references DIR]

Per task: the reference loop (one fresh env, the preset's RNG stream started once, LIBERO's hard
reset and ``set_init_state(init[k])`` for trials 0, 1, 2, an episode of 50 fixed random actions
after each) against one env of ours running trials 2, 0, 1 with the fast reset (so trial 2 is
reached by replaying two resets, the others from the states already reached, each after another
trial's episode). What is compared, bit for bit, is in ``tests/reset_equivalence.py``.

Default: every suite (the standard ones and the 16 LIBERO-PRO variants) under the OpenVLA preset
(robosuite 1.4.1 emulated, agentview 256), and the standard suites under the FLOWER preset
(robosuite 1.4.0, agentview and wrist 224, its shipped layout streams). ``--hard``: also check
``--hard-reset``. ``--leave-out``: afterwards, in the same env, each piece the fast reset restores
left out of one trial, and whether that trial then differs (the piece is "caught");
``--references DIR`` keeps the reference snapshots between runs (they take most of the time).
About 1-2 min per task on a loaded 2-core CPU (most of it the references), 35-45 s with them kept.
"""

from __future__ import annotations

import argparse
import pickle
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from reset_equivalence import PIECES, mismatches, ours, reference  # noqa: E402

from libero_ivra.presets import STANDARD_SUITES, load_policy_preset, load_suite, suite_names  # noqa: E402
from libero_ivra.sim.rendering import configure_headless  # noqa: E402

TRIALS = 3
ORDER = [2, 0, 1]  # trial 2 replays two resets; 0 and 1 start from states already reached


def cached_reference(folder: Path | None, preset: str, benchmark: str, task_id: int, protocol):
    path = folder / f"{preset}-{benchmark}-{task_id}.pkl" if folder else None
    if path is not None and path.exists():
        return pickle.loads(path.read_bytes())
    ref = reference(benchmark, task_id, protocol, TRIALS)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(pickle.dumps(ref))
    return ref


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suites", help="comma-separated suites (default: all for openvla, the standard ones for flower)")
    parser.add_argument("--presets", default="openvla,flower")
    parser.add_argument("--tasks", help="comma-separated task ids (default: every task)")
    parser.add_argument("--hard", action="store_true", help="also check --hard-reset")
    parser.add_argument("--leave-out", default="", help=f"comma-separated pieces to leave out of one trial each, "
                                                         f"afterwards: {', '.join(PIECES)}, or all")
    parser.add_argument("--references", type=Path, help="folder keeping the reference snapshots between runs")
    args = parser.parse_args()
    configure_headless()

    pieces = list(PIECES) if args.leave_out == "all" else [p for p in args.leave_out.split(",") if p]
    if unknown := set(pieces) - set(PIECES):
        parser.error(f"unknown pieces {sorted(unknown)}; known: {', '.join(PIECES)}")
    exact = [(k, None) for k in ORDER]
    left_out = [(ORDER[i % len(ORDER)], piece) for i, piece in enumerate(pieces)]
    results: dict[str, list[str]] = {"exact": [], "differ": [], "error": []}
    caught: dict[str, list[str]] = {p: [] for p in pieces}
    started = time.monotonic()
    for preset in args.presets.split(","):
        protocol = load_policy_preset(preset).protocol
        names = args.suites.split(",") if args.suites else (suite_names() if preset == "openvla" else STANDARD_SUITES)
        for name in names:
            suite = load_suite(name)
            for task_id in ([int(t) for t in args.tasks.split(",")] if args.tasks else range(suite.n_tasks)):
                label = f"{preset} {suite.benchmark} task {task_id}"
                t0 = time.monotonic()
                try:
                    ref = cached_reference(args.references, preset, suite.benchmark, task_id, protocol)
                    runs = exact + left_out
                    found = mismatches(ref, runs, ours(suite.benchmark, task_id, protocol, runs))
                    if args.hard:
                        found |= {f"--hard-reset {k}": v for k, v in
                                  mismatches(ref, exact, ours(suite.benchmark, task_id, protocol, exact, True)).items()}
                except Exception as e:  # noqa: BLE001 - reported per task, the check goes on
                    results["error"].append(label)
                    print(f"{label}: ERROR {type(e).__name__}: {e}", flush=True)
                    continue
                wrong = {k: v for k, v in found.items() if "without" not in k}
                results["differ" if wrong else "exact"].append(label)
                for piece in pieces:
                    if any(f"without {piece} " in k for k in found):
                        caught[piece].append(label)
                verdict = f"DIFFERS {wrong}" if wrong else "bit-identical"
                if pieces:
                    verdict += "; leaving out " + ", ".join(
                        f"{p} {'caught' if label in caught[p] else 'not caught'}" for p in pieces)
                print(f"{label}: {verdict} ({time.monotonic() - t0:.0f} s)", flush=True)

    total = sum(len(v) for v in results.values())
    what = "fast reset" + (" and --hard-reset" if args.hard else "")
    print(f"\n{what}: {len(results['exact'])}/{total} tasks bit-identical to the hard reset, "
          f"{len(results['differ'])} differ, {len(results['error'])} errors ({(time.monotonic() - started) / 60:.0f} min)")
    for label in results["differ"] + results["error"]:
        print(f"  {label}")
    for piece, labels in caught.items():
        print(f"leaving out {piece}: caught on {len(labels)}/{total} tasks")
    return 1 if results["error"] or results["differ"] else 0


if __name__ == "__main__":
    sys.exit(main())
