"""The ``libero-ivra`` command line (typer). Errors a user can fix: one line, exit code 2."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer
from typer.exceptions import Abort, Exit, TyperException
from rich.console import Console

from libero_ivra.errors import UserError

app = typer.Typer(add_completion=False, no_args_is_help=True, help="LIBERO benchmark runner for IVRA on VLA policies.")
console = Console()
err_console = Console(stderr=True)


def _parse_ints(value: str | None, what: str) -> tuple[int, ...] | None:
    if value is None or value.strip() == "":
        return None
    try:
        return tuple(int(v) for v in value.split(",") if v.strip() != "")
    except ValueError:
        raise UserError(f"{what} must be a comma-separated list of integers, got {value!r}") from None


@app.command()
def run(
    suite: str = typer.Option(..., help="Suite name (spatial, object, goal, long, 90, ...) or a suite TOML file."),
    model: str = typer.Option(..., help="Policy preset (openvla, flower, zero, random) or a preset TOML file."),
    tasks: Optional[str] = typer.Option(None, help="Comma-separated task ids (default: all)."),
    trials: Optional[int] = typer.Option(None, help="Trials per task (default: the suite's 50)."),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", help="Policy-step limit (default: the protocol's)."),
    out: Path = typer.Option(Path("runs"), help="Output folder; results go to OUT/results.sqlite."),
    checkpoint: Optional[str] = typer.Option(None, help="Local checkpoint folder or hub id (default: the preset's)."),
    ivra: bool = typer.Option(False, "--ivra/--no-ivra", help="Apply IVRA at inference."),
    ivra_layer: Optional[str] = typer.Option(None, "--ivra-layer", help="LLM layer(s), e.g. 20 or 19,20."),
    ivra_lambda: Optional[float] = typer.Option(None, "--ivra-lambda", help="Mixing weight in [0, 1]."),
    ivra_position: Optional[str] = typer.Option(None, "--ivra-position", help="P0, P1, P2, P3, P4 or output."),
    ivra_source: Optional[str] = typer.Option(None, "--ivra-source", help="Affinity features, e.g. dino:-2."),
    ivra_clip: Optional[bool] = typer.Option(None, "--ivra-clip/--no-ivra-clip", help="Clip negative affinities."),
    device: str = typer.Option("auto", help="auto, cpu, cuda or cuda:N."),
    workers: int = typer.Option(1, help="Env slots evaluated together (one batched policy call per step)."),
    fresh: bool = typer.Option(False, "--fresh", help="Start a new run instead of resuming."),
) -> None:
    """Evaluate a policy on a suite; resumes the matching run in OUT/results.sqlite."""
    from libero_ivra.report.tables import print_run_table
    from libero_ivra.run.progress import RunProgress
    from libero_ivra.run.runner import STORE_NAME, execute
    from libero_ivra.spec import build_spec

    spec = build_spec(
        suite=suite, model=model, tasks=_parse_ints(tasks, "--tasks"), trials=trials, max_steps=max_steps,
        checkpoint=checkpoint, ivra=ivra, ivra_layers=_parse_ints(ivra_layer, "--ivra-layer"),
        ivra_lambda=ivra_lambda, ivra_position=ivra_position, ivra_source=ivra_source, ivra_clip=ivra_clip,
    )
    with RunProgress(console) as progress:
        run_name, todo = execute(
            spec, out, fresh=fresh, device=device, workers=workers,
            on_start=progress.start, on_episode=progress.advance,
        )
    print_run_table(console, out / STORE_NAME, run_name, spec)


@app.command()
def suites(as_json: bool = typer.Option(False, "--json", help="Machine-readable output.")) -> None:
    """List the suites with their task ids, instructions and step limits."""
    from libero_ivra.protocol import load_suite, suite_names
    from libero_ivra.sim.libero_env import task_infos

    listing = []
    for name in suite_names():
        s = load_suite(name)
        listing.append({
            "name": s.name, "benchmark": s.benchmark, "n_tasks": s.n_tasks, "max_steps": s.max_steps,
            "trials": s.trials,
            "tasks": [{"task_id": t.task_id, "name": t.name, "instruction": t.instruction} for t in task_infos(s.benchmark)],
        })
    if as_json:
        print(json.dumps(listing, indent=2))
        return
    from rich.table import Table

    for s in listing:
        table = Table(title=f"{s['name']} ({s['benchmark']}): {s['n_tasks']} tasks, max {s['max_steps']} steps, {s['trials']} trials")
        table.add_column("task", justify="right")
        table.add_column("instruction")
        for t in s["tasks"]:
            table.add_row(str(t["task_id"]), t["instruction"])
        console.print(table)


@app.command()
def results(
    out: Path = typer.Argument(..., help="Output folder of a run (holding results.sqlite) or the store file."),
    as_json: bool = typer.Option(False, "--json", help="Machine-readable output."),
) -> None:
    """Per-task and per-suite success of every run in a results store."""
    from libero_ivra.report.tables import print_results, results_summary
    from libero_ivra.run.runner import STORE_NAME
    from libero_ivra.store import Store

    path = out / STORE_NAME if out.is_dir() else out
    with Store.open(path) as store:
        summary = results_summary(store)
    if as_json:
        print(json.dumps(summary, indent=2))
    else:
        print_results(console, summary)


@app.command("make-tiny")
def make_tiny(
    model: str = typer.Argument(..., help="openvla or flower."),
    out: Path = typer.Argument(..., help="Folder to write the checkpoint into."),
    seed: int = typer.Option(0, help="Seed of the random weights."),
) -> None:
    """Write a tiny random checkpoint in the official layout (for tests and demos; not a real model)."""
    import importlib

    from libero_ivra.policies import MODEL_KINDS

    if model not in MODEL_KINDS:
        raise UserError(f"make-tiny knows {', '.join(MODEL_KINDS)}, got {model!r}")
    maker = getattr(importlib.import_module(f"libero_ivra.policies.{model}"), "make_tiny_checkpoint", None)
    if maker is None:
        raise UserError(f"model {model!r} is not implemented yet")
    maker(out, seed=seed)
    console.print(f"wrote a tiny random {model} checkpoint to {out}")


def main(argv: list[str] | None = None) -> None:
    """Entry point: user errors and usage errors become one line on stderr and exit code 2."""
    command = typer.main.get_command(app)
    try:
        command.main(args=argv, prog_name="libero-ivra", standalone_mode=False)
    except UserError as e:
        _fail(str(e))
    except Abort:
        err_console.print("aborted", markup=False)
        sys.exit(130)
    except Exit as e:
        sys.exit(e.exit_code)
    except TyperException as e:  # usage errors raised by typer's command-line parser
        if type(e).__name__ == "NoArgsIsHelpError":
            e.show()
            sys.exit(0)
        _fail(e.format_message().splitlines()[0] if hasattr(e, "format_message") else str(e), getattr(e, "exit_code", 2))


def _fail(message: str, code: int = 2) -> None:
    err_console.print(f"error: {message}", markup=False, highlight=False, soft_wrap=True)
    sys.exit(code)


if __name__ == "__main__":
    main()
