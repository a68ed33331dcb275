"""Headless EGL set-up: a clear error when EGL cannot start, and a safe library load order."""

import os
import subprocess
import sys


def _python(code, **env):
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          env={**os.environ, **env})


def test_egl_failure_is_one_line_naming_the_packages(tmp_path):
    out = tmp_path / "out"
    done = subprocess.run(
        [sys.executable, "-c", "from libero_ivra.cli import main; main()", "run", "--suite", "goal", "--model", "zero",
         "--tasks", "0", "--trials", "1", "--max-steps", "1", "--out", str(out)],
        capture_output=True, text=True, timeout=300, env={**os.environ, "__EGL_VENDOR_LIBRARY_FILENAMES": "/nonexistent.json"},  # no EGL driver
    )
    assert done.returncode == 2
    lines = [ln for ln in done.stderr.splitlines() if not ln.startswith("[robosuite WARNING]")]
    assert len(lines) == 1 and lines[0].startswith("error: headless EGL rendering could not start")
    assert "libegl1 libegl-mesa0 libgl1-mesa-dri" in lines[0]
    assert not (out / "results.sqlite").exists()


def test_torch_loads_after_rendering_started():
    # Mesa's llvmpipe and triton both bring LLVM: triton must be loaded before the EGL context.
    done = _python("from libero_ivra.sim.rendering import check_egl; check_egl(); import torch, torchvision; print('ok')")
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-2000:]
