"""The consoles of command output (stdout) and of errors and notes (stderr)."""

from __future__ import annotations

import os
import sys

from rich.console import Console

#: The line width of output that is not a terminal: enough for any table and line this tool prints.
LOG_WIDTH = 10_000


class _OutputConsole(Console):
    def on_broken_pipe(self) -> None:
        """``libero-ivra suites | head``: the reader closed the pipe, having what it wanted; exit 0 quietly
        (rich would exit 1)."""
        quiet_stdout()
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


def note(text: str) -> None:
    """One line on stderr, as written (no markup, no highlighting, no wrapping)."""
    err_console.print(text, markup=False, highlight=False, soft_wrap=True)


def quiet_stdout() -> None:
    """Point stdout at /dev/null, so that flushing it at exit raises no second broken pipe."""
    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError):  # no file descriptor (a captured stream): nothing left to flush
        pass
