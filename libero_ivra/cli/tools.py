"""Tools beside the runs: ``make-tiny`` (random checkpoints in the official layouts) and ``plan``
(how many paired episodes an effect needs)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from libero_ivra.cli.console import console
from libero_ivra.cli.options import KINDS, listed, parse_names, whole_run_names
from libero_ivra.errors import UserError

def make_tiny(
    model: str = typer.Argument(..., help=f"Model kind: {listed(KINDS, ' or ')}."),
    out: Path = typer.Argument(..., help="Folder to write the checkpoint into."),
    seed: int = typer.Option(0, help="Seed of the random weights."),
) -> None:
    """Write a tiny random checkpoint in the official layout (for tests and demos; not a real model)."""
    import importlib

    from libero_ivra.kinds import MODEL_KINDS

    if model not in MODEL_KINDS:
        raise UserError(f"make-tiny knows {', '.join(MODEL_KINDS)}, got {model!r}")
    importlib.import_module(f"libero_ivra.policies.{model}").make_tiny_checkpoint(out, seed=seed)
    console.print(f"wrote a tiny random {model} checkpoint to {out}")


def plan(
    effect: float = typer.Option(..., help="Paired difference to detect, in points (e.g. 1.0); under 0.1 reads "
                                           "as a fraction and is refused."),
    discordance: Optional[float] = typer.Option(
        None, help="Discordant pairs (episodes where A and B disagree), in points: percent of the paired "
                   "episodes, e.g. 8; under 1 reads as a fraction and is refused."),
    from_runs: Optional[tuple[str, str]] = typer.Option(
        None, "--from", help="Measure the discordance on two stored runs A B instead."),
    out: Path = typer.Option(Path("runs"), help="Folder holding results.sqlite (with --from)."),
    suite: Optional[str] = typer.Option(
        None, help="Suite(s) to express the plan in (default: the runs' suite, else the standard suites)."),
    alpha: float = typer.Option(0.05, help="Significance level of the two-sided exact McNemar test."),
    power: float = typer.Option(0.8, help="Power to reach."),
    plus: bool = typer.Option(False, "--plus", help="Express the plan per LIBERO-Plus dimension (its tasks that "
                                                    "build here, over the four suites, one trial each)."),
    as_json: bool = typer.Option(False, "--json", help="Machine-readable output."),
) -> None:
    """How many paired episodes an exact McNemar test needs to detect an effect, in LIBERO terms.

    Both --effect and --discordance are in percentage points of the paired episodes."""
    from libero_ivra.planning import check_given_points, make_plan
    from libero_ivra.presets import STANDARD_SUITES
    from libero_ivra.report.terminal import print_plan

    if (discordance is None) == (from_runs is None):
        raise UserError("give either --discordance POINTS or --from RUN_A RUN_B")
    check_given_points(effect, discordance)
    suites = list(parse_names(suite, "--suite") or STANDARD_SUITES)
    source = "given"
    if from_runs is not None:
        from libero_ivra.report.compare import compare_runs
        from libero_ivra.store import Store, store_path

        from_runs = whole_run_names(store_path(out), from_runs)
        with Store.open(store_path(out)) as store:
            pair = compare_runs(store, *from_runs)
        pooled = pair.pooled.table
        discordant = pooled.a_only + pooled.b_only
        if discordant == 0:
            raise UserError(f"runs {from_runs[0]!r} and {from_runs[1]!r} never disagree on their {pooled.n} shared "
                            "episodes: give --discordance instead")
        discordance = 100 * discordant / pooled.n
        source = f"{discordant} of {pooled.n} shared episodes of {from_runs[0]} and {from_runs[1]}"
        if suite is None:
            suites = [pair.suite_name]
    if plus and suite is not None:
        raise UserError("give either --suite or --plus, not both")
    result = make_plan(effect, discordance, alpha, power, suites, source, plus=plus)
    if as_json:
        print(json.dumps(result.to_dict(), indent=2))
    else:
        print_plan(console, result)
