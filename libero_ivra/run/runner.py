"""A run from spec to stored episodes: validate, resume, build the policy, evaluate, commit.

Nothing is written before the inputs are known to be good: the output folder, an existing
store and the policy (checkpoint) are all checked first.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from libero_ivra.errors import UserError
from libero_ivra.fingerprint import environment_fingerprint
from libero_ivra.policies import build_policy
from libero_ivra.run.pool import LocalPool
from libero_ivra.run.scheduler import evaluate
from libero_ivra.sim.rendering import check_egl
from libero_ivra.spec import EpisodeKey, RunSpec
from libero_ivra.store import EpisodeRecord, Store

STORE_NAME = "results.sqlite"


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
    """Which run to continue and which episodes are still to do (reads, never writes)."""
    keys = spec.episode_keys()
    path = out / STORE_NAME
    if fresh or not path.exists():
        return RunPlan(None, keys, len(keys))
    with Store.open(path) as store:
        run = store.latest_run(spec.spec_hash)
        done = store.finished_keys(run) if run else set()
    return RunPlan(run, [k for k in keys if k not in done], len(keys))


def new_run_name(spec: RunSpec) -> str:
    return f"{spec.label}-{spec.spec_hash[:8]}-{uuid.uuid4().hex[:6]}"


def execute(
    spec: RunSpec,
    out: Path,
    *,
    fresh: bool = False,
    device: str = "auto",
    workers: int = 1,
    on_start: Callable[[str, RunPlan], None] | None = None,
    on_episode: Callable[[EpisodeRecord], None] | None = None,
) -> tuple[str, RunPlan]:
    """Run the episodes of ``spec`` that ``out/results.sqlite`` does not hold yet."""
    if workers < 1:
        raise UserError(f"workers must be at least 1, got {workers}")
    check_out_dir(out)
    todo = plan(spec, out, fresh)
    if not todo.todo:
        if on_start:
            on_start(todo.run or "", todo)
        return todo.run or "", todo

    check_egl()
    policy = build_policy(spec.preset, suite=spec.suite, checkpoint=spec.checkpoint, ivra=spec.ivra, device=device)
    store = Store.open(out / STORE_NAME, create=True)
    try:
        run = todo.run
        if run is None:
            run = new_run_name(spec)
            store.create_run(run, spec.to_dict(), spec.spec_hash, spec.policy_hash, spec.protocol_hash,
                             environment_fingerprint())
        if on_start:
            on_start(run, todo)

        def commit(rec: EpisodeRecord) -> None:
            store.add_episode(run, rec)
            if on_episode:
                on_episode(rec)

        pool = LocalPool(spec.preset.protocol, n_slots=workers)
        try:
            evaluate(pool, policy, todo.todo, max_steps=spec.max_steps, base_seed=spec.seed, on_episode=commit)
        finally:
            pool.close()
            policy.close()
        store.mark_ended(run)
    finally:
        store.close()
    return run, todo
