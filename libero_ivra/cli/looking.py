"""The commands that look at what is stored or shipped: ``suites``, ``results``, ``report``, ``show``,
``affinity``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from libero_ivra.cli.console import console
from libero_ivra.cli.options import (IVRA_OVERRIDES, KINDS, PRESETS, Checkpoint, Device, listed, whole_run_names,
                                     with_options)
from libero_ivra.errors import UserError

def suites(
    as_json: bool = typer.Option(False, "--json", help="Machine-readable output."),
    pro: bool = typer.Option(False, "--pro", help="Also list the 16 LIBERO-PRO robustness variants."),
    plus: bool = typer.Option(False, "--plus", help="List the 28 LIBERO-Plus suites instead: every classified "
                                                    "task with its category, difficulty and whether it builds here."),
) -> None:
    """List the suites with their task ids, instructions and step limits."""
    from libero_ivra.presets import STANDARD_SUITES, load_policy_preset, load_suite, policy_names, suite_names
    from libero_ivra.presets.plus import is_plus, plus_tasks
    from libero_ivra.sim.libero_env import task_infos

    presets = [load_policy_preset(name) for name in policy_names()]
    listing = []
    for name in suite_names():
        s = load_suite(name)
        if is_plus(s.benchmark) != plus or (not plus and not pro and name not in STANDARD_SUITES):
            continue
        tasks = ([t.to_dict() for t in plus_tasks(s.benchmark)] if plus else
                 [{"task_id": t.task_id, "name": t.name, "instruction": t.instruction} for t in task_infos(s.benchmark)])
        listing.append({
            "name": s.name, "benchmark": s.benchmark, "base": s.base or None, "n_tasks": s.n_tasks,
            "max_steps": s.max_steps, "trials": s.trials, "tasks": tasks,
            # Each protocol's limit: LeRobot's (SmolVLA, π0.5) differ from the suite file's (OpenVLA's).
            "max_steps_by_preset": {p.name: p.protocol.max_steps_for(s) for p in presets},
        })
    if as_json:
        print(json.dumps(listing, indent=2))
        return
    from rich.table import Table

    for s in listing:
        title = f"{s['name']} ({s['benchmark']}): {s['n_tasks']} tasks, {s['trials']} trials"
        if plus:
            title += f", {sum(t['buildable'] for t in s['tasks'])} build here"
        table = Table(title=title)
        table.add_column("task", justify="right")
        if plus:
            for column in ("name", "difficulty", "needs"):
                table.add_column(column)
            for t in s["tasks"]:
                table.add_row(str(t["task_id"]), t["name"], str(t["difficulty"] or "-"), t.get("needs", ""))
        else:
            table.add_column("instruction")
            for t in s["tasks"]:
                table.add_row(str(t["task_id"]), t["instruction"])
        console.print(table)
        console.print(f"{s['name']}: max steps {_limits(s['max_steps_by_preset'])}", highlight=False, markup=False,
                      soft_wrap=True)


def _limits(by_preset: dict[str, int]) -> str:
    """E.g. ``220 (openvla, oft, ...), 280 (smolvla, pi05)``: each step limit with the presets that run it."""
    groups: dict[int, list[str]] = {}
    for name, steps in by_preset.items():
        groups.setdefault(steps, []).append(name)
    if len(groups) == 1:
        return str(next(iter(groups)))
    return ", ".join(f"{steps} ({', '.join(names)})" for steps, names in sorted(groups.items()))


preset_app = typer.Typer(no_args_is_help=True, help="The policy presets (policies/*.toml).")


@preset_app.command("show")
def preset_show(
    name: str = typer.Argument(..., help=f"Preset ({listed(PRESETS)}) or a preset TOML file."),
) -> None:
    """Print a preset whole, every default written out: a starting point for one's own (docs/policies.md)."""
    from libero_ivra.presets import load_policy_preset, preset_toml

    print(preset_toml(load_policy_preset(name)), end="")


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
        (name,) = whole_run_names(store_path(out), [run])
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

    (run_name,) = whole_run_names(out / STORE_NAME, [run_name])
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


@with_options(IVRA_OVERRIDES)
def affinity(
    model: str = typer.Option(..., help=f"A preset of a model kind ({listed(KINDS, ' or ')})."),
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
