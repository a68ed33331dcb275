"""Errors a user can fix: the CLI prints them as one line and exits with status 2."""

import difflib
import traceback
from collections.abc import Iterable

#: Longest value a message repeats in full; longer ones are cut (a 5,000-character name says nothing more).
SHOWN_CHARS = 80


def shorten(value: str, limit: int = SHOWN_CHARS) -> str:
    """``value`` as a message shows it: cut to ``limit`` characters, marking the cut."""
    return value if len(value) <= limit else f"{value[:limit - 3]}..."


def describe(exc: BaseException) -> str:
    """One line naming the exception and where it was raised."""
    tb = traceback.extract_tb(exc.__traceback__)
    where = f" at {tb[-1].filename.rsplit('/', 1)[-1]}:{tb[-1].lineno}" if tb else ""
    return f"{type(exc).__name__}: {exc}{where}"


def did_you_mean(value: str, choices: Iterable[str]) -> str:
    """`` (did you mean 'goal'?)`` for the choice closest to a mistyped ``value`` (as click offers one for a
    mistyped command), or ``""`` when none is close."""
    close = difflib.get_close_matches(value, list(choices), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


class UserError(Exception):
    """Bad input or missing resources: reported as one line, exit code 2, no traceback."""


class Stopped(BaseException):
    """SIGINT (Ctrl-C) or SIGTERM: the command stops, exit status 128 + the signal number.

    A BaseException, like KeyboardInterrupt, so that no ``except Exception`` on the way takes it
    for an episode's failure. ``stored`` says what the interrupted command left in its store.
    """

    def __init__(self, signum: int, stored: str = "", runs: tuple[str, ...] = ()) -> None:
        super().__init__(signum, stored)
        self.signum = signum
        self.stored = stored
        self.runs = runs  # the runs the stopped work was writing
