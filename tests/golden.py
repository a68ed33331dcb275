"""Reading the golden fixtures the official code made (tests/fixtures/*_tiny, openvla_preprocess)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterable
from pathlib import Path

import numpy as np

#: A golden tolerance is this multiple of the fixture's own float32 rounding at that stage, measured as
#: ``|ours in float64 - fixture|`` (benchmarks/golden_rounding.py; the figures sit beside each assertion).
#: Our float32 result carries rounding of the same size in another order: measured at most 1.8x the
#: fixture's under ATen's default and AVX2 kernels (AMD EPYC), so 4 leaves a margin of 2 on any CPU.
FACTOR = 4


def assert_within_rounding(actual, want: np.ndarray, rounding: float) -> float:
    """``max |actual - want| <= FACTOR * rounding`` (``rounding``: the fixture's float32 error at this stage)."""
    if hasattr(actual, "detach"):
        actual = actual.detach().cpu().numpy()
    actual = np.asarray(actual)
    assert actual.shape == want.shape, f"shape {actual.shape} != {want.shape}"
    err = float(np.abs(actual.astype(np.float64) - want).max())
    assert err <= FACTOR * rounding, f"max error {err:.3g} > {FACTOR} x the fixture's rounding {rounding:.2g}"
    return err


def golden_checkpoint(fixture: Path, names: Iterable[str], folder: Path) -> Path:
    """The fixture's checkpoint files unchanged in ``folder``, with fixture_meta.json's timm sizes
    merged into config.json (the official config never records them)."""
    for name in names:
        shutil.copy(fixture / name, folder / name)
    config = json.loads((fixture / "config.json").read_text())
    config["timm_overrides"] = json.loads((fixture / "fixture_meta.json").read_text())["timm_overrides"]
    (folder / "config.json").write_text(json.dumps(config))
    return folder


def assert_close_uint8(ours: np.ndarray, theirs: np.ndarray) -> None:
    """The TensorFlow-free image pipeline's tolerance: within one intensity level, on at most 0.1% of the values."""
    assert ours.dtype == np.uint8 and ours.shape == theirs.shape
    diff = np.abs(ours.astype(np.int16) - theirs.astype(np.int16))
    assert diff.max() <= 1
    assert np.count_nonzero(diff) <= 0.001 * diff.size
