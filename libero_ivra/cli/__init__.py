"""The ``libero-ivra`` command line (typer). Errors a user can fix: one line, exit code 2.

A module per command family (``runs``, ``campaigns``, ``looking``, ``tools``, ``serving``) over the shared option
groups and parsers (``options``); ``app`` registers the commands, ``main`` turns errors, interrupts and
closed pipes into exit codes.
"""

from libero_ivra.cli.executor import ERRORS_EXIT, Executor
from libero_ivra.cli.main import main

__all__ = ["ERRORS_EXIT", "Executor", "main"]
