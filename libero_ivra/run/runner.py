"""A run from spec to stored episodes: validate, resume, build the policy, evaluate, commit.

Nothing is written before the inputs are known to be good: the layout, the output folder, an
existing store, the Ray cluster, EGL (probed inside the simulator workers) and the policy
(checkpoint) are all checked first.

Locally the policy stays in this process and the simulators run in worker processes
(``libero_ivra.run.workers``); with the Ray backend the episode keys are sharded over actors
and this process only commits what they send back. Either way this process is the only
writer of the store, and it holds the store's writer lock from planning to the end.

A run that stops early (Ctrl-C, SIGTERM, a full disk, a store that cannot be written) keeps
every episode committed so far, is not marked ended, and resumes on the next identical
command; the message says how many episodes are stored.
"""

from __future__ import annotations

import os
import signal
import sqlite3
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from libero_ivra.errors import Stopped, UserError
from libero_ivra.fingerprint import environment_fingerprint, fingerprint_changes
from libero_ivra.options import ExecutionOptions
from libero_ivra.policies import build_policy
from libero_ivra.run.scheduler import evaluate
from libero_ivra.run.workers import ProcessPool, layout
from libero_ivra.spec import EpisodeKey, RunSpec
from libero_ivra.store import STORE_NAME, EpisodeRecord, Store, no_space, store_error, writer_lock
from libero_ivra.video import VideoRecorder



@dataclass(frozen=True)
class RunPlan:
    run: str | None  # existing run to resume, or None for a new one
    todo: list[EpisodeKey]
    total: int


def check_out_dir(out: Path) -> None:
    """Create the output folder if needed; refuse one we cannot write to, or a read-only store in it."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create output folder {out}: {e.strerror}") from None
    if not out.is_dir():
        raise UserError(f"output path {out} is not a folder")
    if not os.access(out, os.W_OK | os.X_OK):
        raise UserError(f"output folder {out} is not writable")
    store = out / STORE_NAME
    if store.exists() and not os.access(store, os.W_OK):
        raise UserError(f"{store} is read-only; make it writable or choose another --out")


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
    return f"{spec.run_prefix}-{spec.spec_hash[:8]}-{uuid.uuid4().hex[:6]}"


def video_folder(run: str) -> str:
    """Where a run's videos go, relative to the output folder."""
    return f"videos/{run}"


def execute(
    spec: RunSpec,
    out: Path,
    options: ExecutionOptions | None = None,
    *,
    fresh: bool = False,
    wait: bool = False,
    on_start: Callable[[str, RunPlan], None] | None = None,
    on_episode: Callable[[EpisodeRecord], None] | None = None,
) -> tuple[str, RunPlan]:
    """Run the episodes of ``spec`` that ``out/results.sqlite`` does not hold yet.

    ``options`` decide how (device, simulator processes, env slots per policy call, backend,
    video, rendering every step), never what: the episodes are the same under any of them. Another
    process writing the same store is a UserError naming it, or with ``wait`` is waited for.
    """
    options = options or ExecutionOptions()
    check_out_dir(out)
    with writer_lock(out / STORE_NAME, wait=wait):
        return _execute(spec, out, options, fresh, on_start, on_episode)


def _execute(
    spec: RunSpec,
    out: Path,
    options: ExecutionOptions,
    fresh: bool,
    on_start: Callable[[str, RunPlan], None] | None,
    on_episode: Callable[[EpisodeRecord], None] | None,
) -> tuple[str, RunPlan]:
    todo = plan(spec, out, fresh)
    if not todo.todo:
        if on_start:
            on_start(todo.run or "", todo)
        return todo.run or "", todo

    if options.backend == "ray":
        from libero_ivra.run import ray_backend

        cluster = ray_backend.connect(options.ray_address)

        def sharded(run: str, commit: Callable[[EpisodeRecord], None]) -> None:
            ray_backend.run_sharded(cluster, spec, options, todo.todo, commit, out=out, video_folder=video_folder(run))

        try:
            return _run_and_commit(spec, out, todo, on_start, on_episode, sharded)
        finally:
            cluster.shutdown()

    processes, slots = layout(options.n_workers, options.batch_size, len(todo.todo))
    pool = ProcessPool(spec.preset.protocol, n_slots=slots, n_workers=processes,
                       render_every_step=options.render_every_step, hard_reset=options.hard_reset)
    try:
        policy = build_policy(spec, options)
        try:
            def local(run: str, commit: Callable[[EpisodeRecord], None]) -> None:
                recorder = VideoRecorder.for_run(out, video_folder(run), options.video, spec.preset.protocol)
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
    """Open the store, create or continue the run, and let ``body`` feed it finished episodes.

    An interrupt or a failed commit ends the run early with one line saying what is stored.
    """
    path = out / STORE_NAME
    store = Store.open(path, create=True)
    run = todo.run
    try:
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
    except (KeyboardInterrupt, Stopped) as e:
        signum = e.signum if isinstance(e, Stopped) else signal.SIGINT
        raise Stopped(signum, f"{_stored(store, run)} stored in {out}, rerun to resume") from None
    except (OSError, sqlite3.Error) as e:
        if isinstance(e, OSError) and not no_space(e):
            raise
        raise UserError(f"{store_error(path, e)} ({_stored(store, run)} stored; rerunning resumes)") from None
    finally:
        store.close()
    return run, todo


def _stored(store: Store, run: str | None) -> str:
    try:
        n = len(store.finished_keys(run)) if run else 0
    except sqlite3.Error:
        return "the episodes committed before" + (f" of run {run}" if run else "")
    return f"{n} episode{'s' if n != 1 else ''}" + (f" of run {run}" if run else "")
