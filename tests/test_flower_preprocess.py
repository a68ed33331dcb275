"""FLOWER's image transform is torchvision v1 ``Resize(S, antialias=True)`` on the uint8 tensor.

The reference values come from ``torchvision.transforms.Resize`` (v1) itself, on sources whose
resize acts: down (224 -> 112), up (64 -> 112) and non-square, the two views at different sizes.
"""

from __future__ import annotations

import pytest
import torch
from torchvision import transforms as v1
from torchvision.transforms.v2 import functional as v2

from libero_ivra.policies.flower.config import CLIP_MEAN, CLIP_STD, FlowerConfig, ImageTransform
from libero_ivra.policies.flower.modeling import FLOWER, resize_uint8
from libero_ivra.policies.flower.tiny import tiny_config


def smooth_image(seed: int, height: int, width: int) -> torch.Tensor:
    """A uint8 CHW image with real structure (upsampled noise), as camera frames have."""
    gen = torch.Generator().manual_seed(seed)
    coarse = torch.rand((1, 3, max(2, height // 8), max(2, width // 8)), generator=gen) * 255
    fine = torch.nn.functional.interpolate(coarse, size=(height, width), mode="bicubic", align_corners=False)
    return fine.clamp(0, 255).round().to(torch.uint8)[0]


@pytest.fixture(scope="module")
def model(torch_one_thread) -> FLOWER:
    cfg: FlowerConfig = tiny_config(vocab_rows=8)
    return FLOWER(cfg).eval()


SOURCES = [(224, 224), (64, 64), (224, 160), (90, 120), (112, 112)]


@pytest.mark.parametrize("height, width", SOURCES)
def test_resize_is_torchvision_v1_bit_for_bit(height, width):
    image = smooth_image(height * 1000 + width, height, width)
    want = v1.Resize(112, antialias=True)(image)
    got = resize_uint8(image[None], 112)[0]
    assert got.dtype == torch.uint8 and got.shape == want.shape
    assert torch.equal(got, want)
    if (height, width) != (112, 112):
        # The v2 uint8 kernel is not the reference: it differs on a good share of the values.
        assert (v2.resize(image, [112], antialias=True).int() - want.int()).abs().max() >= 1


def test_preprocess_matches_the_reference_transform_for_both_views(model):
    assert model.config.transform == ImageTransform(112, CLIP_MEAN, CLIP_STD)
    reference = v1.Compose([v1.Resize(112, antialias=True), v1.Lambda(lambda x: x.float() / 255.0),
                            v1.Normalize(CLIP_MEAN, CLIP_STD)])
    static, wrist = smooth_image(1, 224, 224), smooth_image(2, 64, 64)  # down and up, different sizes
    for view in (static, wrist):
        hwc = view.permute(1, 2, 0)[None, None]  # [B=1, V=1, H, W, 3] as the policy stacks frames
        got = model.preprocess(hwc)[0, 0]
        assert torch.equal(got, reference(view))


def test_resize_is_a_no_op_when_the_size_fits():
    image = smooth_image(3, 112, 112)[None]
    assert resize_uint8(image, 112) is image
