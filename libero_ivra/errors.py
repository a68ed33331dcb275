"""Errors a user can fix: the CLI prints them as one line and exits with status 2."""


class UserError(Exception):
    """Bad input or missing resources: reported as one line, exit code 2, no traceback."""
