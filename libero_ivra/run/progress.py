"""A run's progress: a rich bar in a terminal; plain lines in a log (cron, CI, ``> log``); a log file always.

In a terminal the bar shows the run's episodes done out of its total (a resumed run's stored ones
included), success so far, elapsed time and ETA, the step of the furthest episode in flight (local
runs), and episodes per Ray node; its run name gives way first when the line is narrow, so the times stay whole
at 80 columns. When stdout is no terminal, every finished episode is one line (run, episode, outcome,
steps, seconds), as OpenVLA's eval logs do, and a summary line follows every ``LIBERO_IVRA_SUMMARY_S``
seconds (default 300). The same episode lines always go to ``OUT/logs/<run>.log`` (appended to when a
run resumes).
"""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path
from typing import TextIO

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Column

from libero_ivra.errors import UserError, shorten
from libero_ivra.options import seconds_from_env
from libero_ivra.store import EpisodeRecord

SUMMARY_ENV = "LIBERO_IVRA_SUMMARY_S"
DEFAULT_SUMMARY_S = 300.0
#: Room the bar keeps for everything but the run name: a 10-cell bar, done/total, success (with errors), times,
#: the step of the furthest episode in flight.
NUMBERS_WIDTH = 80


def summary_interval_s() -> float:
    """Seconds between summary lines in a log (``$LIBERO_IVRA_SUMMARY_S``, default 300, at most a day)."""
    return seconds_from_env(SUMMARY_ENV, DEFAULT_SUMMARY_S, 0.0, 86400.0)


def episode_line(run: str, rec: EpisodeRecord) -> str:
    """E.g. ``goal-openvla-1a2b: libero_goal task 3 trial 7: success, 87 steps, 12.4 s``."""
    outcome = "error" if rec.error else ("success" if rec.success else "failure")
    return (f"{run}: {rec.key.suite} task {rec.key.task_id} trial {rec.key.trial}: {outcome}, "
            f"{rec.steps} steps, {rec.wall_s:.1f} s" + (f" ({shorten(' '.join(rec.error.split()), 160)})" if rec.error else ""))


def clock(seconds: float) -> str:
    """E.g. ``0:02:05``."""
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class RunProgress:
    def __init__(self, console: Console, log_dir: Path | None = None) -> None:
        self._console = console
        self._lines = not console.is_terminal
        self._progress = Progress(
            # The run name is elided first when the line is narrow, so the times stay whole.
            TextColumn("[bold]{task.description}", table_column=Column(
                no_wrap=True, overflow="ellipsis", max_width=max(8, console.width - NUMBERS_WIDTH))),
            BarColumn(bar_width=None if console.width > 100 else 10),
            MofNCompleteColumn(table_column=Column(no_wrap=True)),
            TextColumn("success {task.fields[success]}", table_column=Column(no_wrap=True)),
            TimeElapsedColumn(table_column=Column(no_wrap=True)),
            TextColumn("ETA", table_column=Column(no_wrap=True)),
            TimeRemainingColumn(table_column=Column(no_wrap=True)),
            TextColumn("{task.fields[step]}", table_column=Column(no_wrap=True)),
            TextColumn("{task.fields[nodes]}", table_column=Column(no_wrap=True)),
            console=console,
            transient=False,
            disable=self._lines,
            expand=False,
        )
        self._log_dir = log_dir
        self._log: TextIO | None = None
        self._every_s = summary_interval_s()
        self._task = None
        self._run = ""
        self._total = 0
        self._already = 0  # episodes the run held before this command: counted in done/total, not in the rates
        self._started = self._last_summary = time.monotonic()
        self._done = self._successes = self._errors = 0
        self._nodes: Counter[str] = Counter()  # episodes per Ray node label (Ray backend only)

    def __enter__(self) -> "RunProgress":
        return self  # the bar starts with the first episode: a command that stops before it prints no blank line

    def __exit__(self, *exc: object) -> None:
        if self._task is not None:
            self._progress.__exit__(*exc)
        if self._log is not None:
            if self._done:
                self._write_log(self._summary())
            self._log.close()
            self._log = None

    def start(self, run: str, plan) -> None:
        already = plan.total - len(plan.todo)
        if not plan.todo:
            self._console.print(f"run {run or '-'}: all {plan.total} episodes already stored, 0 new episodes")
            return
        if already:
            first = f"resuming run {run}: {already} of {plan.total} episodes already stored"
        else:
            first = f"run {run}: {plan.total} episodes"
        self._console.print(first, highlight=False, markup=False)
        self._run, self._total, self._already = run, plan.total, already
        self._started = self._last_summary = time.monotonic()
        self._open_log(run)
        self._write_log(first)
        self._progress.start()
        self._task = self._progress.add_task(run, total=plan.total, completed=already, success="-", step="",
                                             nodes="")

    def _open_log(self, run: str) -> None:
        if self._log_dir is None:
            return
        try:
            self._log_dir.mkdir(parents=True, exist_ok=True)
            self._log = open(self._log_dir / f"{run}.log", "a", encoding="utf-8")
        except OSError as e:
            raise UserError(f"cannot write the run log {self._log_dir / f'{run}.log'}: {e.strerror}") from None

    def _write_log(self, line: str) -> None:
        if self._log is not None:
            self._log.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {line}\n")
            self._log.flush()

    def _summary(self) -> str:
        elapsed = time.monotonic() - self._started
        rate = f"{self._successes / self._done:.1%}" if self._done else "-"
        eta = clock(elapsed / self._done * (self._total - self._already - self._done)) if self._done else "-"
        new = f" ({self._done} new)" if self._already else ""
        return (f"{self._run}: {self._already + self._done}/{self._total} episodes{new}, "
                f"success {self._successes}/{self._done}{' new' if self._already else ''} ({rate})"
                + (f", {self._errors} errors" if self._errors else "") + f", elapsed {clock(elapsed)}, ETA {eta}"
                + (f", nodes {nodes}" if (nodes := self._node_counts()) else ""))

    def _node_counts(self) -> str:
        """``label: n`` per Ray node, most episodes first; empty for local runs."""
        return "  ".join(f"{label}: {n}" for label, n in self._nodes.most_common())

    def step(self, steps: int, limit: int) -> None:
        """In a terminal, the step of the furthest episode in flight (a long episode shows it moving)."""
        if self._task is not None and not self._lines:
            self._progress.update(self._task, step=f"step {steps}/{limit}")

    def advance(self, rec: EpisodeRecord) -> None:
        self._done += 1
        self._successes += rec.success
        self._errors += rec.error is not None
        if rec.node is not None:
            self._nodes[rec.node.label] += 1
        line = episode_line(self._run, rec)
        self._write_log(line)
        if self._lines:
            self._console.print(line, highlight=False, markup=False, soft_wrap=True)
            now = time.monotonic()
            if now - self._last_summary >= self._every_s or self._already + self._done == self._total:
                self._last_summary = now
                self._console.print(self._summary(), highlight=False, markup=False, soft_wrap=True)
            return
        text = (f"{self._successes}/{self._done}" + (" new" if self._already else "")
                + (f" ({self._errors} errors)" if self._errors else ""))
        nodes = self._node_counts()
        self._progress.update(self._task, advance=1, success=text, nodes=f"nodes {nodes}" if nodes else "")
        if rec.error:
            self._console.print(
                f"[yellow]episode {rec.key.suite} task {rec.key.task_id} trial {rec.key.trial} failed with an error:[/] {escape(rec.error)}",
                highlight=False,
            )
