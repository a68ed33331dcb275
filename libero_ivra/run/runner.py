"""A run from spec to stored episodes: validate, resume, build the policy, evaluate, commit.

Nothing is written before the inputs are known to be good: the layout, the output folder, an
existing store, the Ray cluster, EGL (probed inside the simulator workers) and the policy
(checkpoint) are all checked first.

Locally the policy stays in this process and the simulators run in worker processes
(``libero_ivra.run.workers``); with the Ray backend the episode keys are sharded over actors
and this process only commits what they send back. Either way this process is the only
writer of the store.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from libero_ivra.errors import UserError
from libero_ivra.fingerprint import environment_fingerprint, fingerprint_changes
from libero_ivra.policies import build_policy
from libero_ivra.run.scheduler import evaluate
from libero_ivra.run.workers import ProcessPool, check_layout, layout, parse_workers
from libero_ivra.spec import EpisodeKey, RunSpec
from libero_ivra.store import EpisodeRecord, Store
from libero_ivra.video import VideoRecorder

STORE_NAME = "results.sqlite"
BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class RunPlan:
    run: str | None  # existing run to resume, or None for a new one
    todo: list[EpisodeKey]
    total: int


def check_out_dir(out: Path) -> None:
    """Create the output folder if needed; refuse one we cannot write to."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create output folder {out}: {e.strerror}") from None
    if not out.is_dir():
        raise UserError(f"output path {out} is not a folder")
    if not os.access(out, os.W_OK | os.X_OK):
        raise UserError(f"output folder {out} is not writable")


def plan(spec: RunSpec, out: Path, fresh: bool) -> RunPlan:
    """Which run to continue and which episodes are still to do (reads, never writes).

    A run is only continued in the environment it was recorded in: when a drift-relevant
    version, the GPU or its driver differ, its episodes would mix two environments, so the
    user is asked for ``--fresh`` instead.
    """
    keys = spec.episode_keys()
    path = out / STORE_NAME
    if fresh or not path.exists():
        return RunPlan(None, keys, len(keys))
    with Store.open(path) as store:
        run = store.latest_run(spec.spec_hash)
        done = store.finished_keys(run) if run else set()
        recorded = store.get_run(run).fingerprint if run else None
    todo = [k for k in keys if k not in done]
    if run and todo:
        changes = fingerprint_changes(recorded, environment_fingerprint(spec.preset.protocol.simulator))
        if changes:
            diffs = ", ".join(f"{c.field} {c.before or 'unknown'} -> {c.after or 'unknown'}" for c in changes)
            raise UserError(f"run {run} was recorded in another environment ({diffs}); resuming it would mix "
                            "episodes of both: pass --fresh to start a new run")
    return RunPlan(run, todo, len(keys))


def new_run_name(spec: RunSpec) -> str:
    return f"{spec.label}-{spec.spec_hash[:8]}-{uuid.uuid4().hex[:6]}"


def video_folder(run: str) -> str:
    """Where a run's videos go, relative to the output folder."""
    return f"videos/{run}"


def _check_options(workers: int | None, batch_size: int | None, backend: str, ray_address: str | None,
                   ray_actors: int | None, video: int) -> None:
    if backend not in BACKENDS:
        raise UserError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend != "ray" and (ray_address is not None or ray_actors is not None):
        raise UserError("--ray-address and --ray-actors need --backend ray")
    if ray_actors is not None and ray_actors < 1:
        raise UserError(f"Ray actors must be at least 1, got {ray_actors}")
    if video < 0:
        raise UserError(f"--video must be 0 or more episodes per task, got {video}")
    check_layout(workers, batch_size)


def execute(
    spec: RunSpec,
    out: Path,
    *,
    fresh: bool = False,
    device: str = "auto",
    workers: int | str = 1,
    batch_size: int | None = None,
    backend: str = "local",
    ray_address: str | None = None,
    ray_actors: int | None = None,
    video: int = 0,
    on_start: Callable[[str, RunPlan], None] | None = None,
    on_episode: Callable[[EpisodeRecord], None] | None = None,
) -> tuple[str, RunPlan]:
    """Run the episodes of ``spec`` that ``out/results.sqlite`` does not hold yet.

    ``workers`` (an int or ``"auto"``) and ``batch_size`` choose the layout: simulator
    processes and env slots per policy call (per Ray actor with ``backend="ray"``). ``video``
    films the first that many trials of each task.
    """
    n_workers = parse_workers(workers)
    _check_options(n_workers, batch_size, backend, ray_address, ray_actors, video)
    check_out_dir(out)
    todo = plan(spec, out, fresh)
    if not todo.todo:
        if on_start:
            on_start(todo.run or "", todo)
        return todo.run or "", todo

    if backend == "ray":
        from libero_ivra.run import ray_backend

        cluster = ray_backend.connect(ray_address)

        def sharded(run: str, commit: Callable[[EpisodeRecord], None]) -> None:
            ray_backend.run_sharded(
                cluster, spec, todo.todo, commit, out=out, device=device, workers=n_workers,
                batch_size=batch_size, actors=ray_actors, video=video, video_folder=video_folder(run),
            )

        try:
            return _run_and_commit(spec, out, todo, on_start, on_episode, sharded)
        finally:
            cluster.shutdown()

    processes, slots = layout(n_workers, batch_size, len(todo.todo))
    pool = ProcessPool(spec.preset.protocol, n_slots=slots, n_workers=processes)
    try:
        policy = build_policy(spec.preset, suite=spec.suite, checkpoint=spec.checkpoint, ivra=spec.ivra, device=device)
        try:
            def local(run: str, commit: Callable[[EpisodeRecord], None]) -> None:
                recorder = None
                if video:
                    protocol = spec.preset.protocol
                    recorder = VideoRecorder(out, video_folder(run), video, protocol.cameras, protocol.rotate_180)
                evaluate(pool, policy, todo.todo, max_steps=spec.max_steps, base_seed=spec.seed,
                         on_episode=commit, recorder=recorder)

            return _run_and_commit(spec, out, todo, on_start, on_episode, local)
        finally:
            policy.close()
    finally:
        pool.close()


def _run_and_commit(
    spec: RunSpec,
    out: Path,
    todo: RunPlan,
    on_start: Callable[[str, RunPlan], None] | None,
    on_episode: Callable[[EpisodeRecord], None] | None,
    body: Callable[[str, Callable[[EpisodeRecord], None]], None],
) -> tuple[str, RunPlan]:
    """Open the store, create or continue the run, and let ``body`` feed it finished episodes."""
    store = Store.open(out / STORE_NAME, create=True)
    try:
        run = todo.run
        if run is None:
            run = new_run_name(spec)
            store.create_run(run, spec.to_dict(), spec.spec_hash, spec.policy_hash, spec.protocol_hash,
                             environment_fingerprint(spec.preset.protocol.simulator))
        if on_start:
            on_start(run, todo)

        def commit(rec: EpisodeRecord) -> None:
            store.add_episode(run, rec)
            if on_episode:
                on_episode(rec)

        body(run, commit)
        store.mark_ended(run)
    finally:
        store.close()
    return run, todo
