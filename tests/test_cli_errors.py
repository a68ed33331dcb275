"""Bad input: one line on stderr, exit code 2, nothing written or corrupted."""

import sqlite3

import pytest

from libero_ivra.cli import main


def _run_cli(capsys, *args):
    with pytest.raises(SystemExit) as exc:
        main(list(args))
    captured = capsys.readouterr()
    return exc.value.code, captured.err.strip()


BASE = ["run", "--suite", "goal", "--model", "zero", "--tasks", "0", "--trials", "1", "--max-steps", "2"]


def _replace(args, flag, value):
    args = list(args)
    args[args.index(flag) + 1] = value
    return args


@pytest.mark.parametrize(
    "args, message",
    [
        (_replace(BASE, "--suite", "nope"), "unknown suite 'nope'"),
        (_replace(BASE, "--model", "nope"), "unknown model 'nope'"),
        (_replace(BASE, "--tasks", "10"), "task id 10 is out of range"),
        (_replace(BASE, "--tasks", "x"), "--tasks must be a comma-separated list of integers"),
        (_replace(BASE, "--trials", "51"), "trials must be between 1 and 50"),
        (_replace(BASE, "--max-steps", "0"), "max steps must be positive"),
        (_replace(BASE, "--max-steps", "-3"), "max steps must be positive"),
        (BASE + ["--checkpoint", "./no/such/checkpoint"], "checkpoint path not found"),
        (_replace(BASE, "--model", "openvla") + ["--checkpoint", "/no/such/dir"], "checkpoint path not found"),
        (BASE + ["--workers", "0"], "workers must be at least 1"),
        (BASE + ["--bogus"], "No such option: --bogus"),
    ],
)
def test_bad_run_input(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    code, err = _run_cli(capsys, *args, "--out", str(out))
    assert code == 2
    assert err.startswith("error: ") and message in err and len(err.splitlines()) == 1
    assert not (out / "results.sqlite").exists()


def test_unwritable_output_folder(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code, err = _run_cli(capsys, *BASE, "--out", str(blocker / "sub"))
    assert code == 2 and "cannot create output folder" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("content", [b"garbage" * 50, None])
def test_corrupt_or_foreign_store_is_refused_and_untouched(tmp_path, capsys, content):
    out = tmp_path / "out"
    out.mkdir()
    store = out / "results.sqlite"
    if content is None:  # a valid SQLite file that belongs to something else
        conn = sqlite3.connect(store)
        conn.execute("CREATE TABLE episodes (x)")
        conn.commit()
        conn.close()
    else:
        store.write_bytes(content)
    before = store.read_bytes()
    for args in (BASE + ["--out", str(out)], ["results", str(out)]):
        code, err = _run_cli(capsys, *args)
        assert code == 2 and "not a libero-ivra results store" in err and len(err.splitlines()) == 1
    assert store.read_bytes() == before
    assert sorted(p.name for p in out.iterdir()) == ["results.sqlite"]


AFFINITY = ["affinity", "--model", "openvla", "--suite", "goal"]


@pytest.mark.parametrize("args, message", [
    (["--trial", "99"], "--trial must be from 0 to 49 (the fixed initial states of a task), got 99"),
    (["--out", "{tmp}"], "--out {tmp} is a folder; name the PNG file to write, e.g. {tmp}/affinity.png"),
    (["--out", "{tmp}/aff/x.txt"], "--out must name a .png file, got {tmp}/aff/x.txt"),
])
def test_affinity_input_is_checked_before_the_model_is_loaded(tmp_path, capsys, tiny_checkpoints, args, message):
    checkpoint = ["--checkpoint", str(tiny_checkpoints / "openvla")]  # located first: it must be there
    code, err = _run_cli(capsys, *AFFINITY, *checkpoint, *[a.format(tmp=tmp_path) for a in args])
    assert code == 2 and err == f"error: {message.format(tmp=tmp_path)}"
    assert list(tmp_path.iterdir()) == []


def test_an_empty_store_file_is_called_empty(tmp_path, capsys):
    (tmp_path / "results.sqlite").touch()  # what `sqlite3 OUT/results.sqlite` leaves behind
    code, err = _run_cli(capsys, "results", str(tmp_path))
    assert code == 2 and "results.sqlite is an empty file" in err and "corrupt" not in err
    assert len(err.splitlines()) == 1 and (tmp_path / "results.sqlite").stat().st_size == 0
