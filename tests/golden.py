"""Reading the golden fixtures the official code made (tests/fixtures/*_tiny, openvla_preprocess)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterable
from pathlib import Path

import numpy as np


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
