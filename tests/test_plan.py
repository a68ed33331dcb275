"""libero-ivra plan: episodes needed, in LIBERO terms, from a given or measured discordance.

Effect and discordance are both in percentage points of the paired episodes; a given value that is
plainly a fraction (an effect under 0.1 points, a discordance under 1 point) is refused, never reread."""

from __future__ import annotations

import json

import pytest
from planted_stores import add_run, open_store, spec

from libero_ivra.cli import main
from libero_ivra.stats import mcnemar_sample_size


def _cli(capsys, *args):
    with pytest.raises(SystemExit) as exc:
        main(list(args))
    return exc.value.code, capsys.readouterr()


def test_json_plan_for_the_papers_one_point(capsys):
    main(["plan", "--effect", "1.0", "--discordance", "8", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert doc["episodes"] == mcnemar_sample_size(0.01, 0.08) and doc["episodes"] > 4500
    assert (doc["effect_points"], doc["discordance_points"]) == (1.0, 8.0)
    assert doc["discordant_pairs"] == pytest.approx(0.08 * doc["episodes"], abs=0.05)
    assert doc["achieved_power"] >= 0.8
    suites = {s["suite"]: s for s in doc["suites"]}
    assert set(suites) == {"spatial", "object", "goal", "long", "90"}
    assert suites["goal"]["tasks"] == 10 and suites["goal"]["trials_per_task"] == -(-doc["episodes"] // 10)
    assert not suites["goal"]["fits"] and not suites["90"]["fits"]  # more than 50 initial states per task


def test_text_plan_says_when_a_suite_has_enough_initial_states(capsys):
    main(["plan", "--effect", "10", "--discordance", "20", "--suite", "goal,90", "--alpha", "0.05", "--power", "0.9"])
    out = " ".join(capsys.readouterr().out.split())
    n = mcnemar_sample_size(0.1, 0.2, power=0.9)
    assert n < 500 and f"{n} paired episodes" in out
    assert f"goal: 10 tasks x {-(-n // 10)} trials" in out and "more than the 50" not in out
    assert "difference of 10.0 points" in out and "at discordance 20 points (given)" in out


def test_plan_from_stored_runs(tmp_path, capsys):
    store = open_store(tmp_path)
    a = add_run(store, spec(tasks=(0, 1), trials=10), lambda k: k.trial < 5)
    b = add_run(store, spec(tasks=(0, 1), trials=10, ivra=True), lambda k: 1 <= k.trial < 6)  # 4 discordant of 20
    store.close()
    main(["plan", "--effect", "5", "--from", a, b, "--out", str(tmp_path), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert doc["discordance_points"] == pytest.approx(20) and doc["discordance_source"].startswith("4 of 20 shared")
    assert doc["episodes"] == mcnemar_sample_size(0.05, 0.2)
    assert [s["suite"] for s in doc["suites"]] == ["goal"]


@pytest.mark.parametrize("args, message", [
    (["--effect", "1"], "give either --discordance POINTS or --from RUN_A RUN_B"),
    (["--effect", "1", "--discordance", "10", "--from", "x", "y"], "give either --discordance"),
    (["--effect", "20", "--discordance", "10"], "needs a discordance of at least 20 points"),
    (["--effect", "0", "--discordance", "10"], "must not be 0"),
    (["--effect", "1", "--discordance", "150"], "the discordance must lie in (0, 100] points, got 150"),
    (["--effect", "1", "--discordance", "-5"], "the discordance must lie in (0, 100] points, got -5"),
    (["--effect", "1", "--discordance", "10", "--power", "1"], "power must lie in (0, 1)"),
    (["--effect", "1", "--discordance", "10", "--suite", "nope"], "unknown suite 'nope'"),
    (["--effect", "x", "--discordance", "10"], "Invalid value for '--effect'"),
    # A fraction where points are asked for: refused with the value in points, never silently reread.
    (["--effect", "1", "--discordance", "0.08"], "--discordance is in points (percent of paired episodes where A "
                                                 "and B disagree), and 0.08 reads as a fraction: give "
                                                 "--discordance 8 for 8%"),
    (["--effect", "0.01", "--discordance", "8"], "--effect is in points, and 0.01 reads as a fraction: give --effect 1 "
                                                 "for that"),
])
def test_bad_plan_input_is_one_line_exit_2(capsys, args, message):
    code, captured = _cli(capsys, "plan", *args)
    err = captured.err.strip()
    assert code == 2 and err.startswith("error: ") and message in err and len(err.splitlines()) == 1


def test_plan_from_runs_that_never_disagree(tmp_path, capsys):
    store = open_store(tmp_path)
    a = add_run(store, spec(), lambda k: k.trial < 5)
    b = add_run(store, spec(ivra=True), lambda k: k.trial < 5)
    store.close()
    code, captured = _cli(capsys, "plan", "--effect", "1", "--from", a, b, "--out", str(tmp_path))
    assert code == 2 and "never disagree on their 20 shared episodes" in captured.err
    code, captured = _cli(capsys, "plan", "--effect", "1", "--from", a, "nope", "--out", str(tmp_path))
    assert code == 2 and len(captured.err.strip().splitlines()) == 1
