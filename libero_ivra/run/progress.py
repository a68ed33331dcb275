"""A rich progress bar for a run: episodes done out of total, success so far, ETA, and episodes per Ray node."""

from __future__ import annotations

from collections import Counter

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from libero_ivra.store import EpisodeRecord


class RunProgress:
    def __init__(self, console: Console) -> None:
        self._progress = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("episodes  success {task.fields[success]}"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            TextColumn("{task.fields[nodes]}"),
            console=console,
            transient=False,
        )
        self._task = None
        self._done = self._successes = self._errors = 0
        self._nodes: Counter[str] = Counter()  # episodes per Ray node label (Ray backend only)

    def __enter__(self) -> "RunProgress":
        return self  # the bar starts with the first episode: a command that stops before it prints no blank line

    def __exit__(self, *exc: object) -> None:
        if self._task is not None:
            self._progress.__exit__(*exc)

    def start(self, run: str, plan) -> None:
        already = plan.total - len(plan.todo)
        if not plan.todo:
            self._progress.console.print(f"run {run or '-'}: all {plan.total} episodes already stored, 0 new episodes")
            return
        if already:
            self._progress.console.print(f"resuming run {run}: {already} of {plan.total} episodes already stored")
        else:
            self._progress.console.print(f"run {run}: {plan.total} episodes")
        self._progress.start()
        self._task = self._progress.add_task(run, total=len(plan.todo), success="-", nodes="")

    def advance(self, rec: EpisodeRecord) -> None:
        self._done += 1
        self._successes += rec.success
        self._errors += rec.error is not None
        text = f"{self._successes}/{self._done}" + (f" ({self._errors} errors)" if self._errors else "")
        if rec.node is not None:
            self._nodes[rec.node.label] += 1
        nodes = "  ".join(f"{label}: {n}" for label, n in self._nodes.most_common())
        self._progress.update(self._task, advance=1, success=text, nodes=f"nodes {nodes}" if nodes else "")
        if rec.error:
            self._progress.console.print(
                f"[yellow]episode {rec.key.suite} task {rec.key.task_id} trial {rec.key.trial} failed with an error:[/] {escape(rec.error)}",
                highlight=False,
            )
