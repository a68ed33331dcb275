"""Suite files and presets are checked (types, the benchmark they name, names used in paths) before anything runs."""

import pytest

from libero_ivra.cli import main
from libero_ivra.spec import build_spec

GOAL = 'benchmark = "libero_goal"\nn_tasks = 10\nmax_steps = 300\ntrials = 50\n'
RUN = ["run", "--model", "zero", "--tasks", "0", "--trials", "1", "--max-steps", "2"]


def _cli(capsys, *args):
    with pytest.raises(SystemExit) as exc:
        main(list(args))
    err = capsys.readouterr().err.strip()
    return exc.value.code, err


def _suite_file(tmp_path, text, name="custom.toml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize(
    "text, tasks, message",
    [
        (GOAL.replace("n_tasks = 10", "n_tasks = 1000"), "500", "n_tasks = 1000, but benchmark 'libero_goal' has 10 tasks"),
        (GOAL.replace("trials = 50", "trials = 1000"), "0", "trials = 1000, but benchmark 'libero_goal' has only 50"),
        (GOAL.replace("libero_goal", "libero_nope"), "0", "unknown benchmark 'libero_nope'"),
        (GOAL + 'base = "libero_nope"\n', "0", "unknown benchmark 'libero_nope'"),
        (GOAL.replace("n_tasks = 10", 'n_tasks = "ten"'), "0", "'n_tasks' must be an integer, got 'ten'"),
        (GOAL.replace("n_tasks = 10", "n_tasks = [1, 2]"), "0", "'n_tasks' must be an integer, got [1, 2]"),
        (GOAL.replace("n_tasks = 10", "n_tasks = 10.7"), "0", "'n_tasks' must be an integer, got 10.7"),
        (GOAL.replace("max_steps = 300", "max_steps = 0"), "0", "'max_steps' must be at least 1"),
        ('name = "x/../../escaped"\n' + GOAL, "0", "'name' must be letters, digits"),
    ],
)
def test_bad_suite_file_is_refused_before_anything_runs(tmp_path, capsys, text, tasks, message):
    out = tmp_path / "out"
    code, err = _cli(capsys, *RUN, "--suite", _suite_file(tmp_path, text), "--tasks", tasks, "--out", str(out))
    assert code == 2 and err.startswith("error: ") and message in err and len(err.splitlines()) == 1, err
    assert not out.exists()


def test_every_field_of_a_suite_file_is_hashed(tmp_path):
    standard = build_spec(suite="goal", model="zero")
    same_fields = build_spec(suite=_suite_file(tmp_path, 'name = "goal"\n' + GOAL), model="zero")
    assert same_fields.spec_hash == standard.spec_hash
    for text in ['name = "mine"\n' + GOAL, 'name = "goal"\n' + GOAL.replace("trials = 50", "trials = 20")]:
        other = build_spec(suite=_suite_file(tmp_path, text), model="zero", trials=1)
        assert other.spec_hash != standard.spec_hash
        assert other.protocol_hash != standard.protocol_hash


def test_shipped_suites_match_their_benchmarks():
    from libero_ivra.presets import load_suite, suite_names
    from libero_ivra.sim.benchmarks import check_suite

    for name in suite_names():
        check_suite(load_suite(name))


ZERO = """name = "{name}"
kind = "zero"
[protocol]
image_size = {size}
cameras = [{cameras}]
rotate_180 = true
wait_steps = {wait}
wait_action = [0, 0, 0, 0, 0, 0, -1]
"""


def _preset(tmp_path, name="z", size="96", cameras='"agentview"', wait="2"):
    path = tmp_path / "preset.toml"
    path.write_text(ZERO.format(name=name, size=size, cameras=cameras, wait=wait))
    return str(path)


@pytest.mark.parametrize(
    "fields, message",
    [
        (dict(size="-1"), "'image_size' must be at least 1, got -1"),
        (dict(size='"big"'), "'image_size' must be an integer"),
        (dict(wait="-3"), "'wait_steps' must be at least 0, got -3"),
        (dict(cameras='"agentvew"'), "cameras must be a non-empty list of agentview"),
        (dict(cameras=""), "cameras must be a non-empty list"),
        (dict(name="x/../../../../escaped"), "'name' must be letters, digits"),
        (dict(name=".."), "'name' must be letters, digits"),
    ],
)
def test_bad_preset_is_refused(tmp_path, capsys, fields, message):
    out = tmp_path / "out"
    args = ["run", "--suite", "goal", "--model", _preset(tmp_path, **fields), "--tasks", "0", "--trials", "1"]
    code, err = _cli(capsys, *args, "--out", str(out))
    assert code == 2 and message in err and len(err.splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.parametrize("tasks, message", [("0,0", "task id 0 is listed more than once"),
                                            (" ", "--tasks must list at least one value"),
                                            (",", "--tasks must list at least one value")])
def test_bad_task_lists(tmp_path, capsys, tasks, message):
    out = tmp_path / "out"
    code, err = _cli(capsys, "run", "--suite", "goal", "--model", "zero", "--tasks", tasks, "--out", str(out))
    assert code == 2 and message in err and len(err.splitlines()) == 1, err
    assert not out.exists()


def test_paths_built_from_names_stay_inside_the_output_folder(tmp_path):
    from libero_ivra.errors import UserError
    from libero_ivra.presets import load_policy_preset
    from libero_ivra.spec import EpisodeKey
    from libero_ivra.video import VideoRecorder, inside

    assert inside(tmp_path, "videos/run/a.mp4") == (tmp_path / "videos/run/a.mp4").resolve()
    with pytest.raises(UserError, match="outside the output folder"):
        inside(tmp_path, "videos/../../escaped.mp4")
    recorder = VideoRecorder.for_run(tmp_path, "videos/run", 1, load_policy_preset("zero").protocol)
    with pytest.raises(UserError, match="outside the output folder"):
        recorder.open(EpisodeKey("../../../escaped", 0, 0), "task")


@pytest.mark.parametrize("source", [
    '{"kind": "compare", "source": {"store": 5, "pairs": [["a", "b"]], "labels": ["A", "B"]}}',
    '{"kind": "nightly", "source": {"store": "s", "night": "n", "checks": [1], "alpha": 0.05, "min_effect": 5,'
    ' "fail_on_drift": false}}',
])
def test_edited_report_json_is_one_line(tmp_path, capsys, source):
    (tmp_path / "report.json").write_text(source)
    code, err = _cli(capsys, "report", str(tmp_path))
    assert code == 2 and "does not name stored runs in the expected form" in err and len(err.splitlines()) == 1, err


# -- values that used to slip through, or to end in a traceback -------------------------------------------


RUN_GOAL = ["run", "--suite", "goal", "--model", "zero", "--tasks", "0", "--trials", "1", "--max-steps", "2"]
LONG = "a" * 5000


@pytest.mark.parametrize("args, message", [
    (["--tasks", "0,,1"], "--tasks has an empty entry between its commas: '0,,1'"),
    (["--tasks", "٣"], "--tasks must be a comma-separated list of integers, got '٣'"),
    (["--tasks", "1_0"], "--tasks must be a comma-separated list of integers"),
    (["--suite", LONG], "suite 'aaaa"),
    (["--model", LONG], "model 'aaaa"),
    (["--model", "flower", "--checkpoint", "{tmp}", "--flow-embedding-source", ""], "the <Flow> embedding source must name"),
    (["--model", "flower", "--checkpoint", "{tmp}", "--flow-embedding-source", "ü/ñ"], "the <Flow> embedding source 'ü/ñ' is neither"),
    (["--model", "flower", "--checkpoint", "{tmp}", "--flow-embedding-source", LONG], "is neither a file, a folder nor a hub id"),
    (["--checkpoint", LONG], "is no usable path"),
])
def test_bad_values_are_one_line_before_anything_runs(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    run = list(RUN_GOAL)
    for flag, value in zip(args[::2], args[1::2]):
        value = value.replace("{tmp}", str(tmp_path))  # an existing folder: the checkpoint is located first
        if flag in run:
            run[run.index(flag) + 1] = value
        else:
            run += [flag, value]
    code, err = _cli(capsys, *run, "--out", str(out))
    assert code == 2 and err.startswith("error: ") and message in err and len(err.splitlines()) == 1, err
    assert len(err) < 400  # a 5,000-character value is not repeated whole
    assert not out.exists()


def test_a_binary_or_unknown_keyed_suite_file_is_refused(tmp_path, capsys):
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe" * 20)
    code, err = _cli(capsys, *RUN, "--suite", str(binary), "--out", str(tmp_path / "out"))
    assert code == 2 and "is not a UTF-8 text file" in err and len(err.splitlines()) == 1, err
    misspelt = _suite_file(tmp_path, GOAL + "max_step = 20\n")
    code, err = _cli(capsys, *RUN, "--suite", misspelt, "--out", str(tmp_path / "out"))
    assert code == 2 and "unknown keys max_step" in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("value", ["0", "-1", "abc", "nan", "inf", "1e309", "0.001"])
def test_a_bad_worker_deadline_is_refused_before_a_run_exists(tmp_path, capsys, monkeypatch, value):
    monkeypatch.setenv("LIBERO_IVRA_WORKER_TIMEOUT_S", value)
    out = tmp_path / "out"
    code, err = _cli(capsys, *RUN_GOAL, "--out", str(out))
    assert code == 2 and "LIBERO_IVRA_WORKER_TIMEOUT_S must be a number of seconds from 1 to 86400" in err, err
    assert len(err.splitlines()) == 1 and not out.exists()


SMALL = ["--model", "zero", "--tasks", "0", "--trials", "1", "--max-steps", "1"]


@pytest.mark.parametrize("args, message", [
    (["sweep", "--suite", "goal,goal", *SMALL], "--suite lists 'goal' more than once"),
    (["sweep", "--suite", "goal", *SMALL, "--ivra-lambda", "0.1,,0.3"], "--ivra-lambda has an empty entry"),
    (["sweep", "--suite", "goal", *SMALL, "--ivra-lambda", "nan"], "--ivra-lambda must be a comma-separated"),
    (["compare", "--suite", "goal,goal", *SMALL], "--suite lists 'goal' more than once"),
    (["plan", "--effect", "nan", "--discordance", "8"], "the effect must be a finite number of points, got nan"),
])
def test_bad_campaign_values_are_one_line(tmp_path, capsys, args, message):
    code, err = _cli(capsys, *args, "--out", str(tmp_path / "out"))
    assert code == 2 and message in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "out").exists()


def test_a_nightly_min_effect_of_nan_is_refused(tmp_path, capsys):
    config = tmp_path / "nightly.toml"
    config.write_text('suites = ["goal"]\nmodels = ["zero"]\ntasks = [0]\ntrials = 1\nmax_steps = 1\n'
                      '[regression]\nmin_effect = nan\n')
    code, err = _cli(capsys, "nightly", "--config", str(config), "--store", str(tmp_path / "store"))
    assert code == 2 and "the minimum effect must be from 0 to 100 percentage points, got nan" in err, err
    assert not (tmp_path / "store").exists()
