"""TensorFlow-free LIBERO preprocessing vs TensorFlow 2.22 (tests/fixtures/openvla_preprocess)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from golden import assert_close_uint8

from libero_ivra.policies.prismatic.observation import (
    center_crop,
    crop_box,
    jpeg_round_trip,
    lanczos_resize,
    libero_preprocess,
)

FIXTURE = Path(__file__).parent / "fixtures" / "openvla_preprocess" / "preprocess.npz"
IMAGES = range(5)  # LIBERO agentview, LIBERO wrist, gradient, noise, checkerboard


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    return dict(np.load(FIXTURE))


def test_crop_box_is_the_reference_float32_box(reference):
    np.testing.assert_array_equal(crop_box(), reference["crop_box"][0])


@pytest.mark.parametrize("k", IMAGES)
def test_jpeg_round_trip(reference, k):
    np.testing.assert_array_equal(jpeg_round_trip(reference[f"input_{k}"]), reference[f"jpeg_{k}"])


@pytest.mark.parametrize("k", IMAGES)
def test_lanczos_resize(reference, k):
    assert_close_uint8(lanczos_resize(reference[f"jpeg_{k}"]), reference[f"resized_{k}"])


@pytest.mark.parametrize("k", IMAGES)
def test_center_crop(reference, k):
    np.testing.assert_array_equal(center_crop(reference[f"resized_{k}"]), reference[f"cropped_{k}"])


@pytest.mark.parametrize("k", IMAGES)
def test_whole_pipeline(reference, k):
    assert_close_uint8(libero_preprocess(reference[f"input_{k}"], crop=True), reference[f"cropped_{k}"])
    assert_close_uint8(libero_preprocess(reference[f"input_{k}"], crop=False), reference[f"resized_{k}"])
