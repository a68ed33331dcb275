"""Every command the README shows exists as written: each ``libero-ivra`` command (in its code blocks
and its tables, optional ``[...]`` parts left out and put in) parses, its subcommands and options
known; each ``make`` target is the Makefile's. The first commands also run as written
(tests/test_new_user.py)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from libero_ivra.cli.main import main

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()


def _commands(prefix: str) -> list[str]:
    """The README's commands that start with ``prefix``: code-block lines (continuations joined, comments
    dropped) and inline code spans."""
    found = []
    for block in re.findall(r"```(?:bash|console)?\n(.*?)```", README, flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" #")[0].strip().removeprefix("$ ").removeprefix(".venv/bin/")
            if line.startswith(prefix + " "):
                found.append(line)
    found += [span for span in re.findall(r"`([^`]+)`", README.replace("```", "")) if span.startswith(prefix + " ")]
    return found


def _variants(command: str) -> list[list[str]]:
    """The command without its optional ``[...]`` parts, and with all of them."""
    bare = re.sub(r"\s*\[[^\]]*\]", "", command)
    full = re.sub(r"\[([^\]]*)\]", r"\1", command)
    return [shlex.split(bare)[1:], shlex.split(full)[1:]]


CLI = sorted({tuple(v) for c in _commands("libero-ivra") for v in _variants(c)})


def test_the_readme_shows_every_command_family():
    names = {args[0] for args in CLI}
    assert names >= {"run", "compare", "sweep", "nightly", "baseline", "results", "show", "report", "affinity",
                     "suites", "make-tiny", "plan"}, names


@pytest.mark.parametrize("args", CLI, ids=" ".join)
def test_each_readme_command_parses(args, capsys):
    """``--help`` after the command: click parses every word first (an unknown command or option is exit 2),
    then prints the help instead of running."""
    try:
        main([*args, "--help"])
    except SystemExit as e:
        pytest.fail(f"libero-ivra {' '.join(args)}: exit {e.code}: {capsys.readouterr().err.strip()}")
    assert "Usage: libero-ivra" in capsys.readouterr().out


def test_each_readme_make_target_is_the_makefiles():
    targets = set(re.findall(r"^([a-z][\w-]*):", (ROOT / "Makefile").read_text(), flags=re.M))
    used = {shlex.split(c)[1] for c in _commands("make")}
    assert used >= {"venv", "test", "libero", "nightly"} and used <= targets, used - targets
