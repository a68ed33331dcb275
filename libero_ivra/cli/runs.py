"""The commands that run episodes of one configuration or a family of them: ``run``, ``compare``, ``sweep``."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from libero_ivra.cli.arms import DryRun, checked
from libero_ivra.cli.console import console
from libero_ivra.cli.executor import Executor
from libero_ivra.cli.options import (EXECUTION, IVRA_OVERRIDES, PRESETS, Checkpoint, Fresh, InstructionSource,
                                     IvraClip, IvraSource, MaxSteps, NActionSteps, Numerics, Server, Tasks, Trials, Wait,
                                     FlowEmbeddingSource, listed,
                                     parse_floats, parse_ints, parse_names, whole_run_names, with_options)
from libero_ivra.errors import UserError

def print_coverage(spec) -> None:
    """Say which of a LIBERO-Plus suite's tasks run, when not all of them do."""
    from libero_ivra.presets.plus import coverage_note

    if note := coverage_note(spec.suite.name, spec.suite.benchmark, spec.tasks):
        console.print(note, highlight=False, markup=False, soft_wrap=True)


@with_options(IVRA_OVERRIDES, EXECUTION)
def run(
    suite: str = typer.Option(..., help="Suite name (spatial, object, goal, long, 90, ...; or LIBERO's, e.g. "
                                        "libero_goal) or a suite TOML file."),
    model: str = typer.Option(..., help=f"Policy preset ({listed(PRESETS)}) or a preset TOML file "
                                        "(its kind may name your own class: docs/policies.md)."),
    tasks: Tasks = None,
    trials: Trials = None,
    max_steps: MaxSteps = None,
    out: Path = typer.Option(Path("runs"), help="Output folder; results go to OUT/results.sqlite."),
    checkpoint: Checkpoint = None,
    ivra: bool = typer.Option(False, "--ivra/--no-ivra", help="Apply IVRA at inference."),
    flow_embedding_source: FlowEmbeddingSource = None,
    numerics: Numerics = None,
    server: Server = None,
    instruction_source: InstructionSource = None,
    n_action_steps: NActionSteps = None,
    fresh: Fresh = False,
    wait: Wait = False,
    ivra_overrides: dict = None,
    options: Any = None,
) -> None:
    """Evaluate a policy on a suite; resumes the matching run in OUT/results.sqlite."""
    from libero_ivra.report.eval_info import write_eval_info
    from libero_ivra.report.tables import print_run_table
    from libero_ivra.spec import build_spec
    from libero_ivra.store import STORE_NAME

    spec = build_spec(suite=suite, model=model, tasks=parse_ints(tasks, "--tasks"), trials=trials,
                      max_steps=max_steps, checkpoint=checkpoint, ivra=ivra, numerics=numerics,
                      n_action_steps=n_action_steps, flow_embedding_source=flow_embedding_source, server=server,
                      instruction_source=instruction_source, **ivra_overrides)
    print_coverage(spec)
    with Executor(options, fresh=fresh, wait=wait) as execute:
        run_name = execute(spec, out)
        print_run_table(console, out / STORE_NAME, run_name, spec)
        if (out / STORE_NAME).exists():
            info = write_eval_info(out / STORE_NAME, run_name)
            console.print(f"eval_info: {info} (lerobot-eval's layout)", highlight=False, markup=False, soft_wrap=True)
    execute.exit_on_errors()


@with_options(IVRA_OVERRIDES, EXECUTION)
def compare(
    suite: Optional[str] = typer.Option(None, help="Suite name(s), comma-separated, e.g. goal or spatial,goal."),
    model: Optional[str] = typer.Option(None, help=f"Policy preset ({listed(PRESETS)}) or TOML file, run "
                                                                 "with IVRA off (A) and on (B)."),
    runs: Optional[tuple[str, str]] = typer.Option(None, "--runs", help="Compare two stored runs A B instead "
                                                                        "(a unique start of a name will do)."),
    tasks: Tasks = None,
    trials: Trials = None,
    max_steps: MaxSteps = None,
    checkpoint: Checkpoint = None,
    numerics: Numerics = None,
    server: Server = None,
    instruction_source: InstructionSource = None,
    n_action_steps: NActionSteps = None,
    fresh: Fresh = False,
    wait: Wait = False,
    out: Path = typer.Option(Path("runs"), help="Folder holding results.sqlite; the report goes to "
                                                         "OUT/reports/A_vs_B/, listed in OUT/reports/index.html."),
    dry_run: DryRun = False,
    ivra_overrides: dict = None,
    options: Any = None,
) -> None:
    """Paired A/B comparison (IVRA off vs on on the same episodes), or of two stored runs with --runs."""
    from libero_ivra.campaigns.ab import ab_specs, run_ab
    from libero_ivra.report.compare import compare as compare_pairs
    from libero_ivra.report.terminal import print_comparison
    from libero_ivra.report.writer import REPORTS_DIR, comparison_folder, write_comparison, write_index
    from libero_ivra.store import STORE_NAME, Store

    if runs and (suite or model):
        raise UserError("give either --runs A B or --suite and --model, not both")
    if not runs and not (suite and model):
        raise UserError("compare needs --suite and --model (to run the A/B) or --runs A B (stored runs)")
    if runs and dry_run:
        raise UserError("--dry-run plans the A/B runs of --suite and --model; --runs compares stored runs")
    specs = None if runs else ab_specs(list(parse_names(suite, "--suite")), model, tasks=parse_ints(tasks, "--tasks"),
                                        trials=trials, max_steps=max_steps, checkpoint=checkpoint, numerics=numerics,
                                        server=server, instruction_source=instruction_source,
                                        n_action_steps=n_action_steps, **ivra_overrides)
    if specs and checked([s for pair in specs for s in pair], options, out, fresh, dry_run):
        return
    with Executor(options, fresh=fresh, wait=wait) as execute:
        if not runs:
            for a, _ in specs:
                print_coverage(a)
        pairs = [whole_run_names(out / STORE_NAME, runs)] if runs else run_ab(specs, out, execute)
        store_path = out / STORE_NAME
        with Store.open(store_path) as store:
            comparison = compare_pairs(store, pairs)
        reports = out / REPORTS_DIR
        html = write_comparison(reports / comparison_folder([tuple(p) for p in pairs]), store_path, comparison)
        write_index(reports)
        print_comparison(console, comparison, html)
    execute.exit_on_errors()


@with_options(EXECUTION)
def sweep(
    suite: str = typer.Option(..., help="Suite name(s), comma-separated, e.g. goal or spatial,goal."),
    model: str = typer.Option(..., help="Policy preset; its IVRA settings fill the axes left out."),
    ivra_layer: Annotated[Optional[str], typer.Option(
        "--ivra-layer", "--ivra-layers-from",
        help="Grid: first IVRA layer(s), e.g. 11,19,20 (each a stack of --ivra-layer-count layers).")] = None,
    ivra_layer_count: Annotated[Optional[str], typer.Option(
        "--ivra-layer-count", help="Grid: consecutive layers stacked from each first layer, e.g. 1,2,3.")] = None,
    ivra_lambda: Annotated[Optional[str], typer.Option(
        "--ivra-lambda", help="Grid: lambdas, e.g. 0.3,0.7,1.0.")] = None,
    ivra_position: Annotated[Optional[str], typer.Option(
        "--ivra-position", help="Grid: positions, e.g. P0,P2.")] = None,
    ivra_source: IvraSource = None,
    ivra_clip: IvraClip = None,
    tasks: Tasks = None,
    trials: Trials = None,
    max_steps: MaxSteps = None,
    checkpoint: Checkpoint = None,
    server: Server = None,
    n_action_steps: NActionSteps = None,
    fresh: Fresh = False,
    wait: Wait = False,
    out: Path = typer.Option(Path("runs"), help="Folder holding results.sqlite; the report goes to "
                                                "OUT/reports/sweep_BASELINE/, listed in OUT/reports/index.html."),
    yes: bool = typer.Option(False, "--yes", help="Run a sweep over 1000 episodes without asking (or over "
                                                  "1000 grid points)."),
    dry_run: DryRun = False,
    options: Any = None,
) -> None:
    """Sweep IVRA settings: one baseline (IVRA off) and one paired run per grid point; a heatmap per suite."""
    from libero_ivra.campaigns.sweep import SweepGrid, check_episodes, run_sweep, sweep_specs
    from libero_ivra.report.sweep import sweep as sweep_report
    from libero_ivra.report.terminal import print_sweep
    from libero_ivra.report.writer import REPORTS_DIR, sweep_folder, write_index, write_sweep
    from libero_ivra.store import STORE_NAME, Store

    grid = SweepGrid(first_layers=parse_ints(ivra_layer, "--ivra-layer"),
                     layer_counts=parse_ints(ivra_layer_count, "--ivra-layer-count"),
                     lambdas=parse_floats(ivra_lambda, "--ivra-lambda"),
                     positions=parse_names(ivra_position, "--ivra-position"))
    console.print(f"sweep: {grid.size_text}", highlight=False)
    grid.check_size(yes)

    def announce(baseline, cells: int) -> None:
        keys = len(baseline.episode_keys())
        console.print(f"{baseline.suite.name}: {keys} episodes x ({cells} cells + 1 baseline) = "
                      f"{keys * (cells + 1)} episodes", highlight=False)

    plans = sweep_specs(list(parse_names(suite, "--suite")), model, grid, tasks=parse_ints(tasks, "--tasks"),
                        trials=trials, max_steps=max_steps, checkpoint=checkpoint, ivra_source=ivra_source,
                        ivra_clip=ivra_clip, server=server, n_action_steps=n_action_steps, on_suite=announce)
    if checked([s for p in plans for s in (p.baseline, *p.cells)], options, out, fresh, dry_run):
        return
    check_episodes(plans, yes, typer.confirm if sys.stdin.isatty() and console.is_terminal else None)
    with Executor(options, fresh=fresh, wait=wait) as execute:
        runs = run_sweep(plans, out, execute)
        store_path = out / STORE_NAME
        with Store.open(store_path) as store:
            result = sweep_report(store, runs)
        reports = out / REPORTS_DIR
        html = write_sweep(reports / sweep_folder([base for base, _ in runs]), store_path, result)
        write_index(reports)
        print_sweep(console, result, html)
    execute.exit_on_errors()
