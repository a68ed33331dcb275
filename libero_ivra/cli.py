"""The ``libero-ivra`` command line (typer). Errors a user can fix: one line, exit code 2."""

from __future__ import annotations

import functools
import inspect
import json
import re
import signal
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
from typer.exceptions import Abort, Exit, TyperException
from rich.console import Console

from libero_ivra.errors import Stopped, UserError

app = typer.Typer(add_completion=False, no_args_is_help=True, help="LIBERO benchmark runner for IVRA on VLA policies.")

#: The line width of output that is not a terminal: enough for any table and line this tool prints.
LOG_WIDTH = 10_000


class _OutputConsole(Console):
    def on_broken_pipe(self) -> None:
        """``libero-ivra suites | head``: the reader closed the pipe, having what it wanted; exit 0 quietly
        (rich would exit 1)."""
        _quiet_stdout()
        raise SystemExit(0)


def _output_console() -> Console:
    """The console of command output. A terminal keeps its width; anything else (a log, ``| tee``, cron
    mail) gets lines as long as their content, so tables keep every column (rich would lay them out
    at 80 and elide) and long lines stay whole."""
    out = _OutputConsole()
    if not out.is_terminal:
        out.width = LOG_WIDTH
    return out


console = _output_console()
err_console = Console(stderr=True)


_INTEGER = re.compile(r"[+-]?[0-9]+")  # ASCII digits only: int() would also take "٣" or "1_0"
_NUMBER = re.compile(r"[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?")  # finite: no nan, no inf


def _entries(value: str | None, what: str) -> list[str] | None:
    """The comma-separated entries of an option; None when it is absent. A given list must be whole:
    no list at all would mean "all", and an empty entry between commas is a typo, never skipped."""
    if value is None:
        return None
    entries = [v.strip() for v in value.split(",")]
    if not any(entries):
        raise UserError(f"{what} must list at least one value, got {value!r}")
    if "" in entries:
        raise UserError(f"{what} has an empty entry between its commas: {value!r}")
    return entries


def _parse_numbers(value: str | None, what: str, pattern: re.Pattern, kind: type, plural: str) -> tuple | None:
    entries = _entries(value, what)
    if entries is None:
        return None
    if not all(pattern.fullmatch(e) for e in entries):
        raise UserError(f"{what} must be a comma-separated list of {plural}, got {value!r}")
    return tuple(kind(e) for e in entries)


def _parse_ints(value: str | None, what: str) -> tuple[int, ...] | None:
    return _parse_numbers(value, what, _INTEGER, int, "integers")


def _parse_floats(value: str | None, what: str) -> tuple[float, ...] | None:
    return _parse_numbers(value, what, _NUMBER, float, "numbers")


def _parse_names(value: str | None, what: str) -> tuple[str, ...] | None:
    entries = _entries(value, what)
    if entries is None:
        return None
    repeated = sorted({e for e in entries if entries.count(e) > 1})
    if repeated:
        raise UserError(f"{what} lists {repeated[0]!r} more than once")
    return tuple(entries)


def _whole_run_names(store_file: Path, names: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """Run names as stored: a name is taken as it is, a unique prefix of one stored run as that run's name."""
    from libero_ivra.store import Store

    with Store.open(store_file) as store:
        stored = store.run_names()
    whole = []
    for name in names:
        matches = [r for r in stored if r.startswith(name)]
        if name in stored or not matches:
            whole.append(name)  # an unknown name is the store's to refuse, listing the runs
        elif len(matches) == 1:
            whole.append(matches[0])
        else:
            raise UserError(f"{name!r} is the start of {len(matches)} run names ({', '.join(matches[:5])}"
                            f"{', ...' if len(matches) > 5 else ''}): give more of it")
    return tuple(whole)


# Options shared by every command that runs episodes or builds an IVRA configuration: each is
# declared once here, so their names, defaults and help texts cannot drift apart.
Tasks = Annotated[Optional[str], typer.Option(help="Comma-separated task ids (default: all).")]
Trials = Annotated[Optional[int], typer.Option(help="Trials per task (default: the suite's 50).")]
MaxSteps = Annotated[Optional[int], typer.Option("--max-steps", help="Policy-step limit (default: the protocol's).")]
Checkpoint = Annotated[Optional[str], typer.Option(help="Local checkpoint folder or hub id (default: the preset's).")]
IvraLayer = Annotated[Optional[str], typer.Option("--ivra-layer", help="IVRA's LLM layer(s), e.g. 20 or 19,20.")]
IvraLambda = Annotated[Optional[float], typer.Option("--ivra-lambda", help="IVRA's mixing weight in [0, 1].")]
IvraPosition = Annotated[Optional[str], typer.Option("--ivra-position", help="IVRA's position: P0..P4 or output.")]
IvraSource = Annotated[Optional[str], typer.Option("--ivra-source", help="IVRA's affinity features, e.g. dino:-2.")]
IvraClip = Annotated[Optional[bool], typer.Option("--ivra-clip/--no-ivra-clip", help="Clip negative affinities.")]
IvraSpans = Annotated[Optional[str], typer.Option(
    "--ivra-spans", help="Tokens IVRA mixes per image: patches, or released (FLOWER's released IVRA code).")]
FlowEmbeddingSource = Annotated[Optional[str], typer.Option(
    "--flow-embedding-source",
    help="FLOWER's <Flow> embedding: base Florence-2 weights (folder, file or hub id), or checkpoint.")]
Numerics = Annotated[Optional[str], typer.Option(
    "--numerics", help="strict (one sample per forward, batch-invariant, as the reference; the preset default) "
                       "or fast (one batched forward per step).")]
Device = Annotated[str, typer.Option(help="auto, cpu, cuda or cuda:N.")]
Workers = Annotated[str, typer.Option(help="Simulator processes (N or auto: one per usable core), per actor with Ray.")]
BatchSize = Annotated[Optional[int], typer.Option(
    "--batch-size", help="Env slots per batched policy call (default: one per worker).")]
Backend = Annotated[str, typer.Option(help="local, or ray (Ray actors, one GPU each, pull episodes from one queue).")]
RayAddress = Annotated[Optional[str], typer.Option(
    "--ray-address", help="Existing Ray cluster (host:port, ray://host:port, auto); default: start a local one.")]
RayActors = Annotated[Optional[int], typer.Option(
    "--ray-actors", help="Ray actors (default: one per GPU, or one per node without GPUs).")]
Video = Annotated[int, typer.Option("--video", help="Save the first N episodes of each task as MP4 under OUT/videos/.")]
Fresh = Annotated[bool, typer.Option("--fresh", help="Start new runs instead of resuming.")]
Wait = Annotated[bool, typer.Option("--wait", help="Wait while another process writes the same store (default: exit 2).")]
RenderEveryStep = Annotated[bool, typer.Option(
    "--render-every-step", help="Render the cameras on every step, read or not (slower; same episodes).")]
HardReset = Annotated[bool, typer.Option(
    "--hard-reset", help="Start trials with LIBERO's hard reset, the scene rebuilt (slower; same episodes).")]


@dataclass(frozen=True)
class _OptionGroup:
    """Command-line options that travel together and reach a command as one object."""

    name: str  # the keyword the command receives the built object as
    params: tuple[inspect.Parameter, ...]
    build: Callable[..., Any]

    @classmethod
    def of(cls, name: str, build: Callable[..., Any], **options: tuple[Any, Any]) -> "_OptionGroup":
        params = tuple(inspect.Parameter(k, inspect.Parameter.KEYWORD_ONLY, annotation=kind, default=default)
                       for k, (kind, default) in options.items())
        return cls(name, params, build)


def _with(*groups: _OptionGroup):
    """Give a command every option of ``groups``; it receives each group built, as one keyword argument.

    Every command that runs episodes takes the same execution options this way, and every command
    that configures IVRA the same overrides: one declaration, no copies to drift apart.
    """
    def wrap(fn: Callable[..., Any]) -> Callable[..., Any]:
        signature = inspect.signature(fn, eval_str=True)
        own = [p for p in signature.parameters.values() if p.name not in {g.name for g in groups}]

        @functools.wraps(fn)
        def command(**kwargs: Any) -> Any:
            for g in groups:
                kwargs[g.name] = g.build(**{p.name: kwargs.pop(p.name) for p in g.params})
            return fn(**kwargs)

        params = own + [p for g in groups for p in g.params]
        command.__signature__ = signature.replace(parameters=params)
        command.__annotations__ = {p.name: p.annotation for p in params}
        return command
    return wrap


def _ivra_overrides(ivra_layer: str | None, ivra_lambda: float | None, ivra_position: str | None,
                    ivra_source: str | None, ivra_clip: bool | None, ivra_spans: str | None) -> dict[str, Any]:
    """The IVRA settings given on the command line, as ``build_spec`` keywords."""
    return dict(ivra_layers=_parse_ints(ivra_layer, "--ivra-layer"), ivra_lambda=ivra_lambda,
                ivra_position=ivra_position, ivra_source=ivra_source, ivra_clip=ivra_clip, ivra_spans=ivra_spans)


def _execution(**options: Any):
    from libero_ivra.options import ExecutionOptions

    return ExecutionOptions(**options)


IVRA_OVERRIDES = _OptionGroup.of(
    "ivra_overrides", _ivra_overrides, ivra_layer=(IvraLayer, None), ivra_lambda=(IvraLambda, None),
    ivra_position=(IvraPosition, None), ivra_source=(IvraSource, None), ivra_clip=(IvraClip, None),
    ivra_spans=(IvraSpans, None))
EXECUTION = _OptionGroup.of(
    "options", _execution, device=(Device, "auto"), workers=(Workers, "1"), batch_size=(BatchSize, None),
    backend=(Backend, "local"), ray_address=(RayAddress, None), ray_actors=(RayActors, None), video=(Video, 0),
    render_every_step=(RenderEveryStep, False), hard_reset=(HardReset, False))


def _listed(names: tuple[str, ...] | list[str], last: str = ", ") -> str:
    return ", ".join(names[:-1]) + last + names[-1] if len(names) > 1 else "".join(names)


def _registry() -> tuple[list[str], tuple[str, ...]]:
    """The shipped policy presets and the model kinds, read from the registry so help texts never go stale."""
    from libero_ivra.policies import MODEL_KINDS
    from libero_ivra.presets import policy_names

    return policy_names(), MODEL_KINDS


PRESETS, KINDS = _registry()


@app.command()
@_with(IVRA_OVERRIDES, EXECUTION)
def run(
    suite: str = typer.Option(..., help="Suite name (spatial, object, goal, long, 90, ...; or LIBERO's, e.g. "
                                        "libero_goal) or a suite TOML file."),
    model: str = typer.Option(..., help=f"Policy preset ({_listed(PRESETS)}) or a preset TOML file "
                                        "(its kind may name your own class: docs/policies.md)."),
    tasks: Tasks = None,
    trials: Trials = None,
    max_steps: MaxSteps = None,
    out: Path = typer.Option(Path("runs"), help="Output folder; results go to OUT/results.sqlite."),
    checkpoint: Checkpoint = None,
    ivra: bool = typer.Option(False, "--ivra/--no-ivra", help="Apply IVRA at inference."),
    flow_embedding_source: FlowEmbeddingSource = None,
    numerics: Numerics = None,
    fresh: Fresh = False,
    wait: Wait = False,
    ivra_overrides: dict = None,
    options: Any = None,
) -> None:
    """Evaluate a policy on a suite; resumes the matching run in OUT/results.sqlite."""
    from libero_ivra.report.tables import print_run_table
    from libero_ivra.spec import build_spec
    from libero_ivra.store import STORE_NAME

    spec = build_spec(suite=suite, model=model, tasks=_parse_ints(tasks, "--tasks"), trials=trials,
                      max_steps=max_steps, checkpoint=checkpoint, ivra=ivra, numerics=numerics,
                      flow_embedding_source=flow_embedding_source, **ivra_overrides)
    with _Executor(options, fresh=fresh, wait=wait) as execute:
        run_name = execute(spec, out)
        print_run_table(console, out / STORE_NAME, run_name, spec)
    execute.exit_on_errors()


@app.command()
def suites(
    as_json: bool = typer.Option(False, "--json", help="Machine-readable output."),
    pro: bool = typer.Option(False, "--pro", help="Also list the 16 LIBERO-PRO robustness variants."),
) -> None:
    """List the suites with their task ids, instructions and step limits."""
    from libero_ivra.presets import STANDARD_SUITES, load_suite, suite_names
    from libero_ivra.sim.libero_env import task_infos

    listing = []
    for name in suite_names():
        if not pro and name not in STANDARD_SUITES:
            continue
        s = load_suite(name)
        listing.append({
            "name": s.name, "benchmark": s.benchmark, "base": s.base or None, "n_tasks": s.n_tasks,
            "max_steps": s.max_steps, "trials": s.trials,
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
    from libero_ivra.store import Store, store_path

    with Store.open(store_path(out)) as store:
        summary = results_summary(store)
    if as_json:
        print(json.dumps(summary, indent=2))
    else:
        print_results(console, summary)


@app.command("make-tiny")
def make_tiny(
    model: str = typer.Argument(..., help=f"Model kind: {_listed(KINDS, ' or ')}."),
    out: Path = typer.Argument(..., help="Folder to write the checkpoint into."),
    seed: int = typer.Option(0, help="Seed of the random weights."),
) -> None:
    """Write a tiny random checkpoint in the official layout (for tests and demos; not a real model)."""
    import importlib

    from libero_ivra.policies import MODEL_KINDS

    if model not in MODEL_KINDS:
        raise UserError(f"make-tiny knows {', '.join(MODEL_KINDS)}, got {model!r}")
    importlib.import_module(f"libero_ivra.policies.{model}").make_tiny_checkpoint(out, seed=seed)
    console.print(f"wrote a tiny random {model} checkpoint to {out}")


#: Exit status of a command whose runs finished with episodes that ended in an error (stored as
#: errors and run again by the same command); 1 stays the nightly's "regression", 2 a user error.
ERRORS_EXIT = 3


@dataclass(frozen=True)
class _Hints:
    """What a command's last line tells the user to do after an interrupt, and after error episodes."""

    interrupted: str
    errors: str


RESUMING = _Hints("rerun to resume", "the same command runs them again")
RESUMING_FRESH = _Hints("rerun without --fresh to resume", "the same command without --fresh runs them again")
NIGHTLY = _Hints("the night wrote no report", "they count as failures in tonight's verdicts")


class _Executor:
    """Executes the runs of one command, one progress bar each, and remembers them.

    Inside ``with``, an interrupt anywhere (a run, its start-up, the report after the runs) says
    what every run of the command has stored; ``exit_on_errors`` ends a command whose runs hold
    error episodes with one line saying so and exit status ``ERRORS_EXIT``.
    """

    def __init__(self, options, fresh: bool, wait: bool, hints: _Hints | None = None) -> None:
        self._options, self._fresh, self._wait = options, fresh, wait
        self._hints = hints or (RESUMING_FRESH if fresh else RESUMING)
        self.runs: list[tuple[Path, str]] = []

    def __call__(self, spec, out: Path) -> str:
        try:
            name = self._run(spec, out)
        except Stopped as e:
            self._remember(out, e.runs)
            raise
        self._remember(out, (name,))
        return name

    def _run(self, spec, out: Path) -> str:
        from libero_ivra.run.progress import RunProgress
        from libero_ivra.run.runner import execute, video_folder

        with RunProgress(console, log_dir=out / "logs") as progress:
            name, _ = execute(spec, out, self._options, fresh=self._fresh, wait=self._wait, on_wait=_note,
                              on_start=progress.start, on_episode=progress.advance)
        if self._options.video and (out / video_folder(name)).is_dir():
            console.print(f"videos: {out / video_folder(name)}/ (the first {self._options.video} trial(s) of each "
                          "task)", highlight=False, markup=False, soft_wrap=True)
        return name

    def _remember(self, out: Path, runs: tuple[str, ...]) -> None:
        self.runs += [(out, r) for r in runs if (out, r) not in self.runs]

    def __enter__(self) -> "_Executor":
        return self

    def __exit__(self, _kind: object, exc: BaseException | None, _tb: object) -> None:
        if isinstance(exc, Stopped):
            exc.stored = self._stored()

    def _stored(self) -> str:
        from libero_ivra.store import STORE_NAME, stored_text

        parts = []
        for out in dict.fromkeys(o for o, _ in self.runs):
            held = stored_text(out / STORE_NAME, [r for o, r in self.runs if o == out])
            if held:
                parts.append(f"{held} stored in {out}")
        return f"{'; '.join(parts)}, {self._hints.interrupted}" if parts else ""

    def _error_line(self) -> str | None:
        """One line on the error episodes of the command's runs, or None when there are none."""
        from libero_ivra.errors import shorten
        from libero_ivra.store import STORE_NAME, Store

        errors, total = [], 0
        for out, run in self.runs:
            with Store.open(out / STORE_NAME) as store:
                rows = store.episodes(run)
            total += len(rows)
            errors += [r for r in rows if r.error]
        if not errors:
            return None
        e = errors[0]
        return (f"{len(errors)} of {total} episodes ended with an error and are stored as errors; "
                f"{self._hints.errors} (first: {e.suite} task {e.task_id} trial {e.trial}: {shorten(e.error, 160)})")

    def exit_on_errors(self) -> None:
        line = self._error_line()
        if line:
            err_console.print(f"error: {line}", markup=False, highlight=False, soft_wrap=True)
            sys.exit(ERRORS_EXIT)


def _note(text: str) -> None:
    err_console.print(text, markup=False, highlight=False, soft_wrap=True)


@app.command()
@_with(IVRA_OVERRIDES, EXECUTION)
def compare(
    suite: Optional[str] = typer.Option(None, help="Suite name(s), comma-separated, e.g. goal or spatial,goal."),
    model: Optional[str] = typer.Option(None, help=f"Policy preset ({_listed(PRESETS)}) or TOML file, run "
                                                                 "with IVRA off (A) and on (B)."),
    runs: Optional[tuple[str, str]] = typer.Option(None, "--runs", help="Compare two stored runs A B instead "
                                                                        "(a unique start of a name will do)."),
    tasks: Tasks = None,
    trials: Trials = None,
    max_steps: MaxSteps = None,
    checkpoint: Checkpoint = None,
    numerics: Numerics = None,
    fresh: Fresh = False,
    wait: Wait = False,
    out: Path = typer.Option(Path("runs"), help="Folder holding results.sqlite; the report goes to "
                                                         "OUT/reports/A_vs_B/, listed in OUT/reports/index.html."),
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
    with _Executor(options, fresh=fresh, wait=wait) as execute:
        if runs:
            pairs = [_whole_run_names(out / STORE_NAME, runs)]
        else:
            specs = ab_specs(list(_parse_names(suite, "--suite")), model, tasks=_parse_ints(tasks, "--tasks"),
                             trials=trials, max_steps=max_steps, checkpoint=checkpoint, numerics=numerics,
                             **ivra_overrides)
            pairs = run_ab(specs, out, execute)
        store_path = out / STORE_NAME
        with Store.open(store_path) as store:
            comparison = compare_pairs(store, pairs)
        reports = out / REPORTS_DIR
        html = write_comparison(reports / comparison_folder([tuple(p) for p in pairs]), store_path, comparison)
        write_index(reports)
        print_comparison(console, comparison, html)
    execute.exit_on_errors()


@app.command()
@_with(EXECUTION)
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
    fresh: Fresh = False,
    wait: Wait = False,
    out: Path = typer.Option(Path("runs"), help="Folder holding results.sqlite; the report goes to OUT/sweep/."),
    yes: bool = typer.Option(False, "--yes", help="Run a grid over the cap of 1000 grid points."),
    options: Any = None,
) -> None:
    """Sweep IVRA settings: one baseline (IVRA off) and one paired run per grid point; a heatmap per suite."""
    from libero_ivra.campaigns.sweep import SweepGrid, run_sweep, sweep_specs
    from libero_ivra.report.sweep import sweep as sweep_report
    from libero_ivra.report.terminal import print_sweep
    from libero_ivra.report.writer import write_sweep
    from libero_ivra.store import STORE_NAME, Store

    grid = SweepGrid(first_layers=_parse_ints(ivra_layer, "--ivra-layer"),
                     layer_counts=_parse_ints(ivra_layer_count, "--ivra-layer-count"),
                     lambdas=_parse_floats(ivra_lambda, "--ivra-lambda"),
                     positions=_parse_names(ivra_position, "--ivra-position"))
    console.print(f"sweep: {grid.size_text}", highlight=False)
    grid.check_size(yes)

    def announce(baseline, cells: int) -> None:
        keys = len(baseline.episode_keys())
        console.print(f"{baseline.suite.name}: {keys} episodes x ({cells} cells + 1 baseline) = "
                      f"{keys * (cells + 1)} episodes", highlight=False)

    plans = sweep_specs(list(_parse_names(suite, "--suite")), model, grid, tasks=_parse_ints(tasks, "--tasks"),
                        trials=trials, max_steps=max_steps, checkpoint=checkpoint, ivra_source=ivra_source,
                        ivra_clip=ivra_clip, on_suite=announce)
    with _Executor(options, fresh=fresh, wait=wait) as execute:
        runs = run_sweep(plans, out, execute)
        store_path = out / STORE_NAME
        with Store.open(store_path) as store:
            result = sweep_report(store, runs)
        print_sweep(console, result, write_sweep(out / "sweep", store_path, result))
    execute.exit_on_errors()


@app.command()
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
    suites = list(_parse_names(suite, "--suite") or STANDARD_SUITES)
    source = "given"
    if from_runs is not None:
        from libero_ivra.report.compare import compare_runs
        from libero_ivra.store import Store, store_path

        from_runs = _whole_run_names(store_path(out), from_runs)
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
    result = make_plan(effect, discordance, alpha, power, suites, source)
    if as_json:
        print(json.dumps(result.to_dict(), indent=2))
    else:
        print_plan(console, result)


@app.command()
def report(
    folder: Optional[Path] = typer.Argument(None, help="A report folder (holding report.json) or the folder "
                                                       "above it."),
    run: Optional[str] = typer.Option(None, "--run", help="Write the report of one stored run instead (a unique "
                                                          "start of its name will do), to OUT/reports/RUN/."),
    out: Path = typer.Option(Path("runs"), help="Folder holding results.sqlite (with --run)."),
) -> None:
    """Re-render a comparison, sweep, run or nightly report from the stored runs its report.json names, or
    write the report of one stored run with --run.

    An output folder re-renders every report under OUT/reports/ (and the index page)."""
    from libero_ivra.campaigns.reports import report_run, rerender
    from libero_ivra.report.writer import REPORTS_DIR, write_index

    if run is not None:
        from libero_ivra.store import store_path

        if folder is not None:
            raise UserError("give either a report FOLDER or --run RUN (with --out OUT), not both")
        (name,) = _whole_run_names(store_path(out), [run])
        html = report_run(store_path(out), name)
        console.print(f"report: {html.parent}/report.{{md,json,html}}", highlight=False, markup=False, soft_wrap=True)
        return
    if folder is None:
        raise UserError("report needs a report FOLDER (to re-render) or --run RUN (one stored run's report)")
    reports = folder / REPORTS_DIR
    if (folder / "report.json").exists():
        targets = [folder]
    elif reports.is_dir() and any((p / "report.json").is_file() for p in reports.iterdir()):
        targets = sorted(p for p in reports.iterdir() if (p / "report.json").is_file())
    else:  # an output folder of an older version (one comparison in OUT/report/), or a sweep's folder above it
        targets = [folder / "report" if (folder / "report").is_dir() else folder]
    for target in targets:
        for path in rerender(target):
            console.print(f"re-rendered {path}", highlight=False, markup=False, soft_wrap=True)
    if targets[0].parent == reports:
        console.print(f"re-rendered {write_index(reports)}", highlight=False, markup=False, soft_wrap=True)


@app.command()
def nightly(
    config: Path = typer.Option(Path("nightly.toml"), help="Nightly matrix (TOML)."),
    store: Optional[Path] = typer.Option(None, help="Nightly store folder (default: the config's, else "
                                                    "~/.cache/libero-ivra/nightly)."),
    wait: Wait = False,
) -> None:
    """Run the nightly matrix, judge each configuration against its baseline; exit 1 on a regression.

    A night that does not finish (interrupted, or failed) writes no report; a night whose episodes
    ended with errors exits 3 after its report."""
    from libero_ivra.campaigns.nightly import load_config, night, write_night
    from libero_ivra.report.terminal import print_nightly

    cfg = load_config(config, store)
    with _Executor(cfg.execution, fresh=True, wait=wait, hints=NIGHTLY) as execute:
        result = night(cfg, execute)
        print_nightly(console, result, write_night(cfg.report, result))
    execute.exit_on_errors()  # a night with error episodes measured the infrastructure, not (only) the policy
    sys.exit(result.exit_code)  # a return value would be dropped by main()'s standalone_mode=False


baseline_app = typer.Typer(no_args_is_help=True, help="Accepted baselines of the nightly store.")
app.add_typer(baseline_app, name="baseline")


def _nightly_store(store: Path | None, config: Path | None) -> Path:
    from libero_ivra.campaigns.nightly import DEFAULT_STORE, load_config

    if store is not None:
        return store.expanduser().resolve()
    return load_config(config).store if config is not None else DEFAULT_STORE.expanduser()


@baseline_app.command("accept")
def baseline_accept(
    runs: Optional[list[str]] = typer.Argument(None, help="Run name(s) to accept."),
    latest: bool = typer.Option(False, "--latest", help="Accept the latest run of every configuration."),
    store: Optional[Path] = typer.Option(None, help="Nightly store folder (default ~/.cache/libero-ivra/nightly)."),
    config: Optional[Path] = typer.Option(None, help="Take the store folder from this nightly config."),
    allow_unfinished: bool = typer.Option(False, "--allow-unfinished",
                                          help="Also accept runs that stopped before their last episode."),
) -> None:
    """Make runs the accepted baselines of their configurations."""
    from libero_ivra.campaigns.baselines import accept, latest_runs
    from libero_ivra.store import STORE_NAME, Store

    folder = _nightly_store(store, config)
    with Store.open(folder / STORE_NAME) as db:
        chosen = list(runs or []) + (latest_runs(db, allow_unfinished) if latest else [])
        if not chosen:
            if latest:
                raise UserError(f"{folder / STORE_NAME} holds no finished run to accept")
            raise UserError("name the run(s) to accept, or pass --latest")
        for b in accept(folder, db, chosen, allow_unfinished):
            console.print(f"accepted {b.run} as the baseline of {b.label}", highlight=False)


@baseline_app.command("list")
def baseline_list(
    store: Optional[Path] = typer.Option(None, help="Nightly store folder (default ~/.cache/libero-ivra/nightly)."),
    config: Optional[Path] = typer.Option(None, help="Take the store folder from this nightly config."),
) -> None:
    """The accepted baseline of each configuration."""
    from libero_ivra.campaigns.baselines import load_baselines
    from libero_ivra.report.fmt import when

    baselines = load_baselines(_nightly_store(store, config))
    if not baselines:
        console.print("no accepted baselines")
    for b in sorted(baselines.values(), key=lambda b: b.label):
        console.print(f"{b.label}: {b.run} (accepted {when(b.accepted_at)})", highlight=False)


@app.command()
def show(
    run_name: str = typer.Argument(..., metavar="RUN", help="Run name, or a unique start of one (see `libero-ivra results`)."),
    task: int = typer.Option(..., help="Task id."),
    trial: int = typer.Option(..., help="Trial (initial-state index)."),
    out: Path = typer.Option(Path("runs"), help="Output folder holding results.sqlite."),
    suite: Optional[str] = typer.Option(None, help="Suite (goal) or its benchmark name (libero_goal), when the "
                                                   "run spans several suites."),
    frames: bool = typer.Option(False, "--frames", help="Replay the stored actions and write a strip of frames."),
    n_frames: int = typer.Option(8, "--n-frames", help="Frames in the strip."),
) -> None:
    """Print one episode's record; with --frames, replay it deterministically and save a frame strip."""
    from libero_ivra.presets import benchmark_name
    from libero_ivra.replay import replay, write_strip
    from libero_ivra.spec import EpisodeKey
    from libero_ivra.store import STORE_NAME, Store
    from libero_ivra.video import inside

    (run_name,) = _whole_run_names(out / STORE_NAME, [run_name])
    with Store.open(out / STORE_NAME) as store:
        meta = store.get_run(run_name)
        stored = meta.stored_spec
        key = EpisodeKey(benchmark_name(suite) if suite else stored.benchmark, task, trial)
        rows = [r for r in store.episodes(run_name) if r.key == key]
        if not rows:
            raise UserError(f"run {run_name!r} has no episode {key.suite} task {task} trial {trial}")
        row, actions = rows[0], store.episode_actions(run_name, key)
    outcome = "error" if row.error else ("success" if row.success else "failure")
    for label, value in [("run", run_name), ("episode", f"{key.suite} task {task} trial {trial}"), ("outcome", outcome),
                         ("steps", row.steps), ("seed", row.seed), ("wall", f"{row.wall_s:.1f} s"),
                         ("error", row.error or "-"), ("video", row.video_path or "-"),
                         ("action digest", row.action_digest), ("first frame hash", row.first_frame_hash or "-")]:
        console.print(f"{label:>16}: {value}", highlight=False, markup=False)
    if not frames:
        return
    if n_frames < 1:
        raise UserError(f"--n-frames must be at least 1, got {n_frames}")
    strip = inside(out, f"frames/{run_name}-{key.suite}-t{task}-i{trial}.png")
    result = replay(stored.protocol, key, actions, n_frames=n_frames)
    path = write_strip(result.frames, strip,
                       f"{run_name}  {key.suite} task {task} trial {trial}: {outcome} after {row.steps} steps")
    replayed = "success" if result.done_at is not None else "no success"
    same_start = "same initial frame" if result.first_frame_hash == row.first_frame_hash else "initial frame DIFFERS (rendering drift?)"
    console.print(f"{'replay':>16}: {replayed}" + (f" at step {result.done_at}" if result.done_at else "") + f", {same_start}",
                  markup=False)
    console.print(f"{'frames':>16}: {path}", markup=False)


@app.command()
@_with(IVRA_OVERRIDES)
def affinity(
    model: str = typer.Option(..., help=f"A preset of a model kind ({_listed(KINDS, ' or ')})."),
    suite: str = typer.Option(..., help="Suite name."),
    task: int = typer.Option(0, help="Task id."),
    trial: int = typer.Option(0, help="Trial (initial-state index)."),
    step: int = typer.Option(0, help="Policy step whose frame is shown (the policy drives the steps before it, IVRA off)."),
    point: Optional[str] = typer.Option(None, help="Reference point X,Y in pixels of the model's input image (default: centre)."),
    grid: bool = typer.Option(False, "--grid", help="Contact sheet over a 3x3 lattice of points instead of one point."),
    view: Optional[str] = typer.Option(None, help="Camera to show (FLOWER has two; default: all the model uses)."),
    checkpoint: Checkpoint = None,
    device: Device = "auto",
    out: Path = typer.Option(Path("affinity.png"), help="PNG file to write."),
    ivra_overrides: dict = None,
) -> None:
    """Draw the affinity maps IVRA uses and what it does to the visual tokens, for one frame."""
    import dataclasses
    import importlib

    from libero_ivra.affinity import draw_figure, grid_points, observation_at
    from libero_ivra.policies import MODEL_KINDS, build_policy
    from libero_ivra.spec import EpisodeKey, build_spec

    spec = build_spec(suite=suite, model=model, tasks=(task,), checkpoint=checkpoint, ivra=True, **ivra_overrides)
    if spec.preset.kind not in MODEL_KINDS:
        raise UserError(f"affinity maps need a model with a vision encoder ({', '.join(MODEL_KINDS)}), got {model!r}")
    if not 0 <= trial < spec.trials:
        raise UserError(f"--trial must be from 0 to {spec.trials - 1} (the fixed initial states of a task), got {trial}")
    if step < 0:
        raise UserError(f"--step must be 0 or more, got {step}")
    if out.is_dir():
        raise UserError(f"--out {out} is a folder; name the PNG file to write, e.g. {out / 'affinity.png'}")
    if out.suffix.lower() != ".png":
        raise UserError(f"--out must name a .png file, got {out}")
    out_dir = out.parent if str(out.parent) else Path(".")
    from libero_ivra.run.runner import check_out_dir

    check_out_dir(out_dir)
    from libero_ivra.options import ExecutionOptions

    ivra_off = dataclasses.replace(spec, ivra=dataclasses.replace(spec.ivra, enabled=False))
    policy = build_policy(ivra_off, ExecutionOptions(device=device))
    try:
        key = EpisodeKey(spec.suite.benchmark, task, trial)
        frames, instruction = observation_at(policy, spec.preset.protocol, key, step)
        adapter = importlib.import_module(f"libero_ivra.policies.{spec.preset.kind}.affinity")
        views = adapter.affinity_views(policy, frames, instruction, spec.ivra)
    finally:
        policy.close()
    if view is not None:
        views = [v for v in views if v.name == view]
        if not views:
            raise UserError(f"--view must be one of the cameras the model uses: {', '.join(spec.preset.protocol.cameras)}")
    h, w = views[0].image.shape[:2]
    if grid:
        points = grid_points((w, h))
    elif point:
        try:
            x, y = (float(v) for v in point.split(","))
        except ValueError:
            raise UserError(f"--point must be X,Y, got {point!r}") from None
        if not (0 <= x < w and 0 <= y < h):
            raise UserError(f"--point ({x:g}, {y:g}) lies outside the {w}x{h} model input image")
        points = [(x, y)]
    else:
        points = [(w / 2, h / 2)]
    ivra = spec.ivra
    title = (f"{spec.preset.name}  {spec.suite.benchmark} task {task} trial {trial} step {step}: \"{instruction}\"\n"
             f"IVRA layer {list(ivra.layers)} {ivra.position}, lambda {ivra.lam}, source {ivra.source}, "
             f"{'negatives clipped' if ivra.clip_negative else 'no clipping'}")
    draw_figure(views, points, out, title=title)
    console.print(f"wrote {out}", markup=False)


def _stop(signum: int, _frame: object) -> None:
    raise Stopped(signum)


def main(argv: list[str] | None = None) -> None:
    """Entry point: user errors and usage errors become one line on stderr and exit code 2.

    Ctrl-C and SIGTERM stop the command (typer would turn a KeyboardInterrupt into a silently
    dropped exit code): one line saying what is stored, exit status 130 or 143.
    """
    from libero_ivra.spec import WARNED_FLOW_SOURCES

    command = typer.main.get_command(app)
    previous = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        _refuse_empty_out(sys.argv[1:] if argv is None else argv)
        with WARNED_FLOW_SOURCES.scope():  # a fallback warning once per command, not once per run
            command.main(args=argv, prog_name="libero-ivra", standalone_mode=False)
    except Stopped as e:
        err_console.print(f"interrupted: {e.stored or 'nothing stored'}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(128 + e.signum)
    except UserError as e:
        _fail(str(e))
    except Abort:
        err_console.print("aborted", markup=False)
        sys.exit(130)
    except Exit as e:
        sys.exit(e.exit_code)
    except BrokenPipeError:  # `libero-ivra suites | head`: the reader has what it wanted
        _quiet_stdout()
        sys.exit(0)
    except SystemExit as e:
        # click ends a command whose output pipe closed (EPIPE) with status 1, once it has wrapped stdout so that
        # nothing more is written; the reader closing the pipe early is no failure.
        if e.code == 1 and type(sys.stdout).__name__.endswith("PacifyFlushWrapper"):
            _quiet_stdout()
            sys.exit(0)
        raise
    except TyperException as e:  # usage errors raised by typer's command-line parser
        if type(e).__name__ == "NoArgsIsHelpError":
            e.show()
            sys.exit(0)
        _fail(e.format_message().splitlines()[0] if hasattr(e, "format_message") else str(e), getattr(e, "exit_code", 2))
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _refuse_empty_out(argv: list[str]) -> None:
    """``--out ""`` reaches a command as ``Path(".")``, the current folder: refuse it before parsing."""
    for i, arg in enumerate(argv):
        if arg == "--":
            return
        if (arg == "--out" and i + 1 < len(argv) and not argv[i + 1].strip()) or arg.strip() == "--out=":
            raise UserError("--out must name a folder (or a file where the command writes one), got ''")


def _quiet_stdout() -> None:
    """Point stdout at /dev/null, so that flushing it at exit raises no second broken pipe."""
    import os

    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError):  # no file descriptor (a captured stream): nothing left to flush
        pass


def _fail(message: str, code: int = 2) -> None:
    err_console.print(f"error: {message}", markup=False, highlight=False, soft_wrap=True)
    sys.exit(code)


if __name__ == "__main__":
    main()
