"""A run from spec to stored episodes: validate, resume, build the policy, evaluate, commit.

Nothing is written before the inputs are known to be good: the layout, the worker deadline, the
output folder, an existing store, the Ray cluster, EGL (probed inside the simulator workers) and
the policy (checkpoint) are all checked first. A new run's row is created with its first
episode, and a new store that no run was written to is removed again, so a run that stops before
its first episode leaves nothing behind.

Locally the policy stays in this process and the simulators run in worker processes
(``libero_ivra.run.workers``); with the Ray backend actors pull the episode keys from one
queue that this process holds, and this process only commits what they send back. Either way this process is the only
writer of the store, and it holds the store's writer lock from planning to the end.

A run that stops early (Ctrl-C, SIGTERM, a full disk, a store that cannot be written, a
simulator that cannot be set up) keeps every episode committed so far, is not marked ended, and
resumes on the next identical command; the message says how many episodes are stored. Episodes
stored with an error are run again by that command too; a run is marked ended once every one of
its episodes is stored without an error.
"""

from __future__ import annotations

import os
import shutil
import signal
import sqlite3
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from libero_ivra.errors import Stopped, UserError
from libero_ivra.fingerprint import checkpoint_fingerprint, environment_fingerprint, fingerprint_changes, with_sources
from libero_ivra.kinds import checkpoint_files
from libero_ivra.options import ExecutionOptions
from libero_ivra.policies import build_policy, loaded_sources, locate_checkpoint
from libero_ivra.run.policy_deadline import policy_deadline_s
from libero_ivra.run.scheduler import evaluate
from libero_ivra.run.warm import warm_pool
from libero_ivra.run.workers import layout, step_deadline_s
from libero_ivra.spec import EpisodeKey, RunSpec
from libero_ivra.store import STORE_NAME, EpisodeRecord, Store, no_space, store_error, stored_text, writer_lock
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


def served_identity(spec: RunSpec) -> dict:
    """The identity of the model the server at ``spec.server`` serves (a UserError, within the connect
    deadline, when it cannot be reached or serves something else than ``spec`` names)."""
    from libero_ivra.policies.remote import probe

    return probe(spec)


def checkpoint_content(spec: RunSpec) -> dict | None:
    """The content fingerprint of everything the model of ``spec`` loads: its checkpoint and the other
    folders it reads (a base VLM, a tokenizer repo); None for the plumbing policies."""
    located = locate_checkpoint(spec.preset, spec.suite, spec.checkpoint)
    if located is None:
        return None
    kind = spec.preset.kind
    content = checkpoint_fingerprint(located.folder, located.local, checkpoint_files(kind))
    sources = {role: checkpoint_fingerprint(source.folder, source.local, patterns)
               for role, (source, patterns) in loaded_sources(kind, located.folder).items()}
    return with_sources(content, sources)


def run_fingerprint(spec: RunSpec, content: dict | None, served: dict | None = None) -> dict:
    """What a new run records: the environment, the checkpoint content it loads and, for a served
    policy, the served model's identity (the server's own environment is the server's)."""
    return {**environment_fingerprint(spec.preset.protocol.simulator), "checkpoint": content,
            **({"server": served} if served is not None else {})}


def plan(spec: RunSpec, out: Path, fresh: bool, content: dict | None = None, served: dict | None = None) -> RunPlan:
    """Which run to continue and which episodes are still to do (reads, never writes).

    A run is only continued in the environment it was recorded in: when a drift-relevant
    version, the GPU or its driver differ, its episodes would mix two environments, so the
    user is asked for ``--fresh`` instead. Likewise a run is only continued with the checkpoint
    content it was recorded with (``content``, its ``checkpoint_fingerprint``): a spec names a
    checkpoint by path, and the weights in that path may have changed since. A served run is only
    continued against a server serving the same model (``served``, the identity in its metadata).
    """
    keys = spec.episode_keys()
    path = out / STORE_NAME
    if fresh or not path.exists():
        return RunPlan(None, keys, len(keys))
    with Store.open(path) as store:
        run = store.latest_run(spec.spec_hash)
        done = store.done_keys(run) if run else set()  # an error episode is run again
        recorded = store.get_run(run).fingerprint if run else None
    todo = [k for k in keys if k not in done]
    if run and todo:
        changes = fingerprint_changes(recorded, environment_fingerprint(spec.preset.protocol.simulator))
        if changes:
            diffs = ", ".join(f"{c.field} {c.before or 'unknown'} -> {c.after or 'unknown'}" for c in changes)
            raise UserError(f"run {run} was recorded in another environment ({diffs}); resuming it would mix "
                            "episodes of both: pass --fresh to start a new run")
        if served is not None and (recorded or {}).get("server") != served:
            raise UserError(f"run {run} was recorded against a server serving another model; resuming it against "
                            f"{spec.server} would mix episodes of two models: pass --fresh to start a new run")
        _check_content(run, spec, (recorded or {}).get("checkpoint"), content)
    return RunPlan(run, todo, len(keys))


def _check_content(run: str, spec: RunSpec, recorded: dict | None, content: dict | None) -> None:
    if content is None or not isinstance(recorded, dict):
        return  # a plumbing policy, or a run stored before runs recorded their checkpoint's content
    if recorded.get("digest") != content["digest"]:
        where = spec.checkpoint or "the preset's checkpoint"
        raise UserError(f"run {run} was recorded with other checkpoint content ({recorded.get('digest')} -> "
                        f"{content['digest']}: {where} changed since); resuming it would mix episodes of two "
                        "models: pass --fresh to start a new run")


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
    on_wait: Callable[[str], None] | None = None,
    on_start: Callable[[str, RunPlan], None] | None = None,
    on_episode: Callable[[EpisodeRecord], None] | None = None,
    on_step: Callable[[int, int], None] | None = None,
) -> tuple[str, RunPlan]:
    """Run the episodes of ``spec`` that ``out/results.sqlite`` does not hold yet (or holds as errors).

    ``options`` decide how (device, simulator processes, env slots per policy call, backend,
    video, rendering every step), never what: the episodes are the same under any of them. Another
    process writing the same store is a UserError naming it, or with ``wait`` is waited for
    (``on_wait`` hears whom for). ``on_step`` hears the steps of the furthest episode in flight
    (local backend). An interrupt raises ``Stopped`` saying what the run has stored.
    """
    started = time.time()  # the run's own start, recorded with its first episode
    options = options or ExecutionOptions()
    step_deadline_s()  # a bad $LIBERO_IVRA_WORKER_TIMEOUT_S is refused before anything starts
    policy_deadline_s()  # and so is a bad $LIBERO_IVRA_POLICY_TIMEOUT_S
    created = not out.exists()
    check_out_dir(out)
    try:
        return _execute_in(spec, out, options, fresh, wait, on_wait, on_start, on_episode, on_step, started)
    finally:
        if created and out.is_dir() and not (out / STORE_NAME).exists():
            shutil.rmtree(out, ignore_errors=True)  # made by this call, no episode stored: nothing is left behind


def _execute_in(spec: RunSpec, out: Path, options: ExecutionOptions, fresh: bool, wait: bool,
                on_wait: Callable[[str], None] | None, on_start: Callable[[str, RunPlan], None] | None,
                on_episode: Callable[[EpisodeRecord], None] | None, on_step: Callable[[int, int], None] | None,
                started: float) -> tuple[str, RunPlan]:
    with writer_lock(out / STORE_NAME, wait=wait, on_wait=on_wait):
        served = served_identity(spec) if spec.server else None
        content = served.get("checkpoint") if served else checkpoint_content(spec)
        todo = plan(spec, out, fresh, content, served)
        run = todo.run or new_run_name(spec)
        if not todo.todo:
            if on_start:
                on_start(run, todo)
            return run, todo
        try:
            _execute(spec, out, options, run, todo, on_start, on_episode, run_fingerprint(spec, content, served), started,
                     on_step)
        except (KeyboardInterrupt, Stopped) as e:
            signum = e.signum if isinstance(e, Stopped) else signal.SIGINT
            held = stored_text(out / STORE_NAME, [run])
            raise Stopped(signum, f"{held} stored in {out}, rerun to resume" if held else "", (run,)) from None
        return run, todo


def _execute(
    spec: RunSpec,
    out: Path,
    options: ExecutionOptions,
    run: str,
    todo: RunPlan,
    on_start: Callable[[str, RunPlan], None] | None,
    on_episode: Callable[[EpisodeRecord], None] | None,
    fingerprint: dict,
    started: float,
    on_step: Callable[[int, int], None] | None = None,
) -> None:
    if options.backend == "ray":
        from libero_ivra.run import ray_backend

        cluster = ray_backend.connect(options.ray_address)
        try:
            def pulled(commit: Callable[[EpisodeRecord], None]) -> None:
                ray_backend.run_pulled(cluster, spec, options, todo.todo, commit, out=out, video_folder=video_folder(run))

            _run_and_commit(spec, out, run, todo, on_start, on_episode, fingerprint, started, pulled)
        finally:
            cluster.shutdown()
        return

    processes, slots = layout(options.n_workers, options.batch_size, len(todo.todo))
    with warm_pool(spec.preset.protocol, slots, processes, render_every_step=options.render_every_step,
                   hard_reset=options.hard_reset) as pool:
        policy = build_policy(spec, options)
        try:
            def local(commit: Callable[[EpisodeRecord], None]) -> None:
                recorder = VideoRecorder.for_run(out, video_folder(run), options.video, spec.preset.protocol)
                evaluate(pool, policy, todo.todo, max_steps=spec.max_steps, base_seed=spec.seed,
                         on_episode=commit, recorder=recorder, on_step=on_step)

            _run_and_commit(spec, out, run, todo, on_start, on_episode, fingerprint, started, local)
        finally:
            policy.close()


def _run_and_commit(
    spec: RunSpec,
    out: Path,
    run: str,
    todo: RunPlan,
    on_start: Callable[[str, RunPlan], None] | None,
    on_episode: Callable[[EpisodeRecord], None] | None,
    fingerprint: dict,
    started: float,
    body: Callable[[Callable[[EpisodeRecord], None]], None],
) -> None:
    """Open (or create) the store and let ``body`` feed it finished episodes; a new run's row comes with its first.

    A failed commit, or a set-up failure the body raises, ends the run early with one line saying
    what is stored; a store this run created and never wrote to is removed again.
    """
    path = out / STORE_NAME
    exists = todo.run is not None

    def commit(rec: EpisodeRecord) -> None:
        nonlocal exists
        if exists:
            store.add_episode(run, rec)
        else:
            store.create_run(run, spec.to_dict(), spec.spec_hash, spec.policy_hash, spec.protocol_hash,
                             fingerprint, first=rec, started_at=started)
            exists = True
        if on_episode:
            on_episode(rec)

    try:
        store = Store.open(path, create=True)
        try:
            if on_start:
                on_start(run, todo)
            body(commit)
            if store.done_keys(run) == store.finished_keys(run):
                store.mark_ended(run)
        finally:
            store.discard()
    except (OSError, sqlite3.Error) as e:
        if isinstance(e, OSError) and not no_space(e):
            raise
        raise UserError(f"{store_error(path, e)} ({_held(path, run)})") from None
    except UserError as e:  # a set-up failure, a store that cannot be created, a lost Ray actor
        raise UserError(f"{e} ({_held(path, run)})") from None


def _held(path: Path, run: str) -> str:
    held = stored_text(path, [run])
    return f"{held} stored; rerunning resumes" if held else "nothing stored"
