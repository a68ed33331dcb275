"""Executing a command's runs: one progress bar each, what an interrupt leaves stored, and the exit
status of runs that hold error episodes."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from libero_ivra.cli.console import console, err_console, note
from libero_ivra.errors import Stopped

#: Exit status of a command whose runs finished with episodes that ended in an error (stored as
#: errors and run again by the same command); 1 stays the nightly's "regression", 2 a user error.
ERRORS_EXIT = 3


@dataclass(frozen=True)
class Hints:
    """What a command's last line tells the user to do after an interrupt, and after error episodes."""

    interrupted: str
    errors: str


RESUMING = Hints("rerun to resume", "the same command runs them again")
RESUMING_FRESH = Hints("rerun without --fresh to resume", "the same command without --fresh runs them again")
NIGHTLY = Hints("the night wrote no report", "they count as failures in tonight's verdicts")


class Executor:
    """Executes the runs of one command, one progress bar each, and remembers them.

    Inside ``with``, an interrupt anywhere (a run, its start-up, the report after the runs) says
    what every run of the command has stored; ``exit_on_errors`` ends a command whose runs hold
    error episodes with one line saying so and exit status ``ERRORS_EXIT``.
    """

    def __init__(self, options, fresh: bool, wait: bool, hints: Hints | None = None) -> None:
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
            name, _ = execute(spec, out, self._options, fresh=self._fresh, wait=self._wait, on_wait=note,
                              on_start=progress.start, on_episode=progress.advance,
                              on_step=progress.step)
        if self._options.video and (out / video_folder(name)).is_dir():
            console.print(f"videos: {out / video_folder(name)}/ (the first {self._options.video} trial(s) of each "
                          "task)", highlight=False, markup=False, soft_wrap=True)
        return name

    def _remember(self, out: Path, runs: tuple[str, ...]) -> None:
        self.runs += [(out, r) for r in runs if (out, r) not in self.runs]

    def __enter__(self) -> "Executor":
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
