"""Odd input is one line and exit 2, never a traceback (issue 35 point 7)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from libero_ivra.cli import main

ROOT = Path(__file__).parent.parent


def test_a_toml_date_in_a_preset_is_one_line(tmp_path, capsys):
    preset = tmp_path / "dated.toml"
    preset.write_text('name = "dated"\nkind = "zero"\n\n[protocol]\nimage_size = 64\ncameras = ["agentview"]\n'
                      'wait_steps = 0\nwait_action = [0, 0, 0, 0, 0, 0, -1]\n\n[model]\nwhen = 2024-01-01T00:00:00\n')
    with pytest.raises(SystemExit) as exc:
        main(["run", "--suite", "goal", "--model", str(preset), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and err == [
        f"error: model {preset}: model.when is a TOML date or time (2024-01-01T00:00:00); no setting takes one"]
    assert not (tmp_path / "out").exists()


def test_an_out_folder_with_bytes_that_are_not_utf8_is_one_line(tmp_path):
    """The name comes from the command line as bytes (a shell passes them on as they are)."""
    out = os.fsencode(tmp_path) + b"/bad\xffname"
    done = subprocess.run([os.fsencode(sys.executable), b"-m", b"libero_ivra.cli", b"run", b"--suite", b"goal",
                           b"--model", b"zero", b"--out", out], capture_output=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=120)
    err = done.stderr.decode().strip().splitlines()
    assert done.returncode == 2 and err == [
        f"error: argument 7 ({tmp_path}/bad\\xffname) is not valid UTF-8; name files and folders in UTF-8"], err
    assert list(tmp_path.iterdir()) == []
