"""IVRA on OpenVLA-OFT: the preset's defaults, per-view affinity, nothing but patches mixed, the figure's views."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from libero_ivra.affinity import capture_block
from libero_ivra.ivra import affinity_weights, ivra_mix
from libero_ivra.policies import build_policy
from libero_ivra.policies.oft import load_oft
from libero_ivra.policies.oft.affinity import affinity_views
from libero_ivra.policies.oft.loading import load_processor
from libero_ivra.presets import IVRAConfig, load_policy_preset
from libero_ivra.spec import build_spec

INSTRUCTIONS = ["open the middle drawer of the cabinet", "put the bowl on the stove", "turn on the stove"]
IVRA = dataclasses.replace(load_policy_preset("oft").ivra, enabled=True)  # layer 20, P0, lambda 0.3, dino:-2, clip
N = 256  # patches per view

pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def tiny(tiny_checkpoints):
    return tiny_checkpoints / "oft"


@pytest.fixture(scope="module")
def loaded(tiny):
    return load_oft(tiny)


@pytest.fixture()
def model(loaded):
    """The shared model, IVRA detached after each test."""
    yield loaded
    loaded.configure_ivra(None)


@pytest.fixture(scope="module")
def batch(tiny):
    """Three prompts of different lengths (so the batch is padded), two views each, normalised proprio."""
    processor = load_processor(tiny)
    rng = np.random.default_rng(5)
    images = [rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for _ in range(2 * len(INSTRUCTIONS))]
    ids = processor.input_ids(INSTRUCTIONS)
    assert len({len(i) for i in ids}) == len(ids)
    proprio = torch.from_numpy(rng.uniform(-1, 1, (len(ids), 8)).astype(np.float32))
    return ids, processor.pixel_values(images).reshape(len(ids), 12, 224, 224), proprio


def layer_input(model, batch, ivra: IVRAConfig | None) -> torch.Tensor:
    """The input of LLM layer 20 for the whole padded batch (after the IVRA hook, when on)."""
    model.configure_ivra(ivra)
    with capture_block(model.language_model.model.layers, 20, at_input=True) as captured:
        model(*batch)
    return captured[0]


def test_a_run_gets_the_preset_defaults(tiny):
    policy = build_policy(build_spec(suite="goal", model="oft", tasks=(0,), trials=1, checkpoint=str(tiny), ivra=True))
    assert policy.model._ivra.config == IVRA and policy.model._ivra_source == ("dino", 1)  # of 3 tiny DINOv2 blocks
    policy.close()
    assert policy.model is None


def test_each_view_pools_over_its_own_patches_and_nothing_else_moves(model, batch):
    off, on = layer_input(model, batch, None), layer_input(model, batch, IVRA)
    patches = slice(1, 1 + 2 * N)
    outside = torch.ones(off.shape[1], dtype=torch.bool)
    outside[patches] = False  # BOS, proprio, prompt, placeholders, stop, padding
    assert torch.equal(off[:, outside], on[:, outside])
    _, tapped = model.embed_images(batch[1], {"dino": 1})
    weights = affinity_weights(tapped["dino"].float())  # [B, 2, 256, 256]: one matrix per view
    expected = ivra_mix(off[:, patches].reshape(len(INSTRUCTIONS), 2, N, -1), weights, IVRA.lam)
    torch.testing.assert_close(on[:, patches], expected.reshape_as(on[:, patches]), rtol=0, atol=0)
    joint = affinity_weights(tapped["dino"].float().flatten(1, 2))  # pooling across both views instead
    across = ivra_mix(off[:, patches], joint, IVRA.lam)
    assert (on[:, patches] - across).abs().max() > 1e-3


def test_lambda_zero_is_bit_identical_and_ivra_changes_the_chunk(model, batch):
    off = model(*batch)
    model.configure_ivra(dataclasses.replace(IVRA, lam=0.0))
    zero = model(*batch)
    assert torch.equal(off.normalized_actions, zero.normalized_actions)
    for source in ("dino:-2", "siglip:0"):
        model.configure_ivra(dataclasses.replace(IVRA, source=source))
        assert not torch.equal(model(*batch).normalized_actions, off.normalized_actions)
    model.configure_ivra(None)
    assert torch.equal(model(*batch).normalized_actions, off.normalized_actions)


def test_affinity_figure_gets_both_views(tiny):
    policy = build_policy(build_spec(suite="goal", model="oft", tasks=(0,), trials=1, checkpoint=str(tiny)))
    rng = np.random.default_rng(0)
    frames = {"agentview": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
              "robot0_eye_in_hand": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
              "robot0_eef_pos": np.array([-0.2, 0.0, 1.1]), "robot0_eef_quat": np.array([1.0, 0.0, 0.0, 0.0]),
              "robot0_gripper_qpos": np.array([0.03, -0.03])}
    views = affinity_views(policy, frames, "open the top drawer", IVRA)
    assert [v.name for v in views] == ["agentview", "robot0_eye_in_hand"]
    for view, image in zip(views, policy.images(frames)):
        assert view.grid == 16 and view.encoder.shape == (N, 32) and view.llm_off.shape == view.llm_on.shape == (N, 64)
        np.testing.assert_array_equal(view.image, image)
        assert not np.array_equal(view.llm_off, view.llm_on)
    assert not np.array_equal(views[0].encoder, views[1].encoder)
    assert policy.model._ivra is None
