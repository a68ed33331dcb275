"""Output that is not a terminal (a CI log, ``| tee``, cron mail) holds every table whole: no column
cut to rich's 80-column fallback, nothing elided."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from planted_stores import add_run, open_store, spec

from libero_ivra.report import fmt

SUITE = "spatial_object"  # a LIBERO-PRO suite: its benchmark name, libero_spatial_object, widens the tables


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> tuple[Path, str, str]:
    """A store with a finished A/B pair of the random policy (2 tasks x 10 trials)."""
    out = tmp_path_factory.mktemp("piped")
    with open_store(out) as db:
        a = add_run(db, spec(suite=SUITE), lambda k: k.trial < 5)
        b = add_run(db, spec(suite=SUITE, ivra=True), lambda k: k.trial < 7)
    return out, a, b


def piped(*args: str) -> str:
    """stdout of ``libero-ivra ARGS`` read through a pipe, as a log sees it (no terminal anywhere)."""
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    done = subprocess.run([sys.executable, "-m", "libero_ivra.cli", *args], capture_output=True, text=True, env=env,
                          stdin=subprocess.DEVNULL, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "…" not in done.stdout
    return done.stdout


def test_compare_prints_every_column_whole(store):
    out, a, b = store
    text = piped("compare", "--runs", a, b, "--out", str(out))
    header = next(line for line in text.splitlines() if "suite" in line)
    assert [h.strip() for h in header.strip("┃ ").split("┃")] == ["suite", *fmt.SUMMARY_HEADERS]
    assert "random + IVRA (layers 20, P0, lambda 0.3, clip, patches spans)" in text
    assert "50.0% (10)" in text and "70.0% (14)" in text and "-0.1 to +37.4" in text


def test_run_and_results_print_the_per_task_table_whole(store):
    out, a, b = store
    # The run is complete: `run` resumes it with nothing to do and prints its table.
    ran = piped("run", "--suite", SUITE, "--model", "random", "--tasks", "0,1", "--trials", "10", "--max-steps", "20",
                "--out", str(out))
    results = piped("results", str(out))
    for text, runs in ((ran, [a]), (results, [a, b])):
        headers = [line for line in text.splitlines() if "mean steps" in line]
        assert len(headers) == len(runs)
        assert all([h.strip() for h in line.strip("┃ ").split("┃")] ==
                   ["suite", "task", "instruction", "success", "rate", "95% CI", "errors", "mean steps"]
                   for line in headers)
        assert text.count("│ libero_spatial_object │") == 3 * len(runs)  # tasks 0 and 1, and the suite's row
    assert f"{a}  (random)" in results and f"{b}  (random + IVRA" in results
