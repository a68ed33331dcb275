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
