"""The entry point: exit codes for user errors, usage errors, interrupts and closed pipes."""

from __future__ import annotations

import os
import signal
import sys

import typer
from typer.exceptions import Abort, Exit, TyperException

from libero_ivra.cli.app import app
from libero_ivra.cli.console import err_console, quiet_stdout
from libero_ivra.errors import Stopped, UserError

def _stop(signum: int, _frame: object) -> None:
    raise Stopped(signum)


def main(argv: list[str] | None = None) -> None:
    """Entry point: user errors and usage errors become one line on stderr and exit code 2.

    Ctrl-C and SIGTERM stop the command (typer would turn a KeyboardInterrupt into a silently
    dropped exit code): one line saying what is stored, exit status 130 or 143.
    """
    from libero_ivra.spec import WARNED_FLOW_SOURCES

    command = typer.main.get_command(app)
    _no_flag_metavars(command)
    previous = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        _refuse_unusable_arguments(sys.argv[1:] if argv is None else argv)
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
        quiet_stdout()
        sys.exit(0)
    except SystemExit as e:
        # click ends a command whose output pipe closed (EPIPE) with status 1, once it has wrapped stdout so that
        # nothing more is written; the reader closing the pipe early is no failure.
        if e.code == 1 and type(sys.stdout).__name__.endswith("PacifyFlushWrapper"):
            quiet_stdout()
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


def _no_flag_metavars(command) -> None:
    """typer's help shows a flag's type, ``<bool>``, as if it took a value (``--json true`` is refused):
    flags show none."""
    for param in command.params:
        if getattr(param, "is_flag", False):
            param.metavar = ""
    help_option = command.get_help_option

    def without_metavar(ctx):
        option = help_option(ctx)  # click makes --help per context
        if option is not None:
            option.metavar = ""
        return option

    command.get_help_option = without_metavar
    for sub in getattr(command, "commands", {}).values():
        _no_flag_metavars(sub)


def _refuse_unusable_arguments(argv: list[str]) -> None:
    """``--out ""`` reaches a command as ``Path(".")``, the current folder: refuse it before parsing.
    An argument with bytes that are not UTF-8 (Python keeps them as lone surrogates) is refused too:
    the store, the reports and the terminal all write names as UTF-8."""
    for i, arg in enumerate(argv):
        try:
            arg.encode("utf-8")
        except UnicodeEncodeError:
            raise UserError(f"argument {i + 1} ({str(os.fsencode(arg))[2:-1]}) is not valid UTF-8; "
                            "name files and folders in UTF-8") from None
        if arg == "--":
            return
        if (arg == "--out" and i + 1 < len(argv) and not argv[i + 1].strip()) or arg.strip() == "--out=":
            raise UserError("--out must name a folder (or a file where the command writes one), got ''")


def _fail(message: str, code: int = 2) -> None:
    err_console.print(f"error: {message}", markup=False, highlight=False, soft_wrap=True)
    sys.exit(code)
