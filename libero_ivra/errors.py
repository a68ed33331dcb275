"""Errors a user can fix: the CLI prints them as one line and exits with status 2."""


class UserError(Exception):
    """Bad input or missing resources: reported as one line, exit code 2, no traceback."""


class Stopped(BaseException):
    """SIGINT (Ctrl-C) or SIGTERM: the command stops, exit status 128 + the signal number.

    A BaseException, like KeyboardInterrupt, so that no ``except Exception`` on the way takes it
    for an episode's failure. ``stored`` says what the interrupted run left in its store.
    """

    def __init__(self, signum: int, stored: str = "") -> None:
        super().__init__(signum, stored)
        self.signum = signum
        self.stored = stored
