"""The arms of a command that runs several (``compare``, ``sweep``, ``nightly``): every arm checked
before the first episode, and with ``--dry-run`` the plan printed instead of run."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from libero_ivra.cli.console import console

DryRun = Annotated[bool, typer.Option(
    "--dry-run", help="Check every arm and print the plan (arms, episodes, estimated time), then exit.")]


def checked(specs: list, options, out: Path, fresh: bool, dry_run: bool) -> bool:
    """Check every arm (``campaigns.arms.check_arms``); with ``dry_run`` print the plan. True when the
    command is to stop here (a dry run)."""
    from libero_ivra.campaigns.arms import check_arms, plan_arms

    check_arms(specs, options)
    if not dry_run:
        return False
    plans = plan_arms(specs, out, fresh)
    for line in plan_lines(plans, options.n_workers):
        console.print(line, highlight=False, markup=False, soft_wrap=True)
    return True


def plan_lines(plans: list, workers: int | None) -> list[str]:
    """The dry run's lines: one per arm, then the total."""
    from libero_ivra.run.progress import clock

    todo = sum(p.todo for p in plans)
    lines = [f"plan: {len(plans)} arm{'s' if len(plans) != 1 else ''}, {todo} episode{'s' if todo != 1 else ''} "
             "to run (all arms checked: specs, checkpoints, model configs, IVRA layers, devices)"]
    for p in plans:
        where = f"resumes {p.resumes}" if p.resumes else "a new run"
        time = (f"about {clock(p.estimate_s)} at {p.episode_s:.1f} s per episode (measured on {p.measured_on})"
                if p.estimate_s is not None else "time unknown (no stored run of this configuration)")
        lines.append(f"  {p.spec.label}: {p.todo} of {p.total} episodes to run, {where}; {time}")
    known = [p.estimate_s for p in plans if p.estimate_s is not None]
    if known:
        slots = f", on one worker; {workers} workers take less" if workers and workers > 1 else ", on one worker"
        partial = "" if len(known) == len(plans) else f" for the {len(known)} arms with a measured time"
        lines.append(f"estimated time: about {clock(sum(known))}{partial}{slots}")
    return lines
