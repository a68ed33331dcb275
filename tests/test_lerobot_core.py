"""The LeRobot core: processors and normaliser files, the three normalisation modes, the LIBERO
state pipeline, resize_with_pad, the Euler grid, chunk noise and the strict loader."""

from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from libero_ivra.errors import UserError
from libero_ivra.policies.lerobot import (
    Feature, Normalizer, assign_strict, chunk_noise, euler_sample, flip_180, image_tensor, libero_state,
    make_att_2d_masks, read_config, read_processors, resize_with_pad, time_grid,
)
from libero_ivra.policies.meta_init import parameters_on_meta

FIXTURE = Path(__file__).parent / "fixtures" / "smolvla_tiny"


@pytest.fixture(scope="module")
def arrays():
    return np.load(FIXTURE / "inputs.npz"), np.load(FIXTURE / "expected.npz")


def test_state_pipeline_and_mean_std_match_the_reference_bit_for_bit(arrays):
    # Exact: the same float32 operations in the same order as LiberoProcessorStep and the normaliser.
    inputs, expected = arrays
    state = libero_state(inputs["robot_state_eef_pos"], inputs["robot_state_eef_quat"], inputs["robot_state_gripper_qpos"])
    assert state.dtype == torch.float32
    np.testing.assert_array_equal(state.numpy(), expected["state_after_env_processor"])
    p = read_processors(FIXTURE)
    np.testing.assert_array_equal(p.normalizer.normalize("observation.state", state).numpy(), expected["state_normalized"])
    chunk = torch.from_numpy(expected["chunk_normalized"])
    np.testing.assert_array_equal(p.unnormalizer.unnormalize("action", chunk).numpy(), expected["chunk_unnormalized"])
    assert p.tokenizer.max_length == 48 and p.tokenizer.padding == "longest" and p.tokenizer.padding_side == "right"


def test_quaternion_with_negative_w_keeps_an_angle_above_pi():
    state = libero_state(np.zeros((1, 3)), np.array([[0.0, 0.0, 0.6, -0.8]]), np.zeros((1, 2)))
    angle = 2 * np.arccos(np.float32(-0.8))
    assert angle > np.pi
    np.testing.assert_allclose(state[0, 3:6].numpy(), [0, 0, angle], rtol=1e-6)
    assert libero_state(np.zeros((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]]), np.zeros((1, 2)))[0, 3:6].abs().sum() == 0


def test_quantiles_min_max_and_identity_follow_lerobot_arithmetic():
    stats = {"a": {"q01": torch.tensor([0.0, 1.0]), "q99": torch.tensor([2.0, 1.0]), "min": torch.tensor([-1.0, 0.0]),
                   "max": torch.tensor([3.0, 0.0])}}
    x = torch.tensor([[1.5, 1.0]])
    q = Normalizer({"a": Feature("a", "ACTION", "QUANTILES")}, stats)
    # 2 (x - q01) / (q99 - q01) - 1; a zero denominator becomes eps (1e-8), so x = q01 maps to -1.
    np.testing.assert_allclose(q.normalize("a", x).numpy(), [[0.5, -1.0]])
    np.testing.assert_allclose(q.unnormalize("a", torch.tensor([[0.5, -1.0]])).numpy(), [[1.5, 1.0]])
    m = Normalizer({"a": Feature("a", "ACTION", "MIN_MAX")}, stats)
    np.testing.assert_allclose(m.normalize("a", torch.tensor([[1.5, 0.0]])).numpy(), [[0.25, -1.0]])
    i = Normalizer({"a": Feature("a", "VISUAL", "IDENTITY")}, {})
    assert i.normalize("a", x) is x
    with pytest.raises(ValueError, match="needs the statistics q01, q99"):
        Normalizer({"a": Feature("a", "ACTION", "QUANTILES")}, {"a": {"mean": torch.zeros(2)}})


def test_mean_std_adds_eps_only_when_normalising():
    n = Normalizer({"s": Feature("s", "STATE", "MEAN_STD")}, {"s": {"mean": torch.tensor([0.0]), "std": torch.tensor([0.0])}})
    assert n.normalize("s", torch.tensor([1e-8]))[0].item() == pytest.approx(1.0, rel=1e-5)  # / (0 + 1e-8)
    assert n.unnormalize("s", torch.tensor([5.0]))[0].item() == 0.0  # x * std + mean, no eps


def test_resize_with_pad_pads_top_and_left():
    img = torch.ones(1, 3, 100, 200)
    out = resize_with_pad(img, 512, 512, pad_value=0)
    assert out.shape == (1, 3, 512, 512)
    assert out[0, 0, :256].abs().sum() == 0 and out[0, 0, 256:].min() == 1  # 200 -> 512 wide, 100 -> 256 high, top pad
    tall = resize_with_pad(torch.ones(1, 1, 200, 100), 512, 512, pad_value=-1)
    assert (tall[0, 0, :, :256] == -1).all() and (tall[0, 0, :, 256:] == 1).all()


def test_images_and_flip(arrays):
    inputs, expected = arrays
    raw = inputs["env_agentview_image_uint8"][:1]
    x = flip_180(image_tensor(raw))
    np.testing.assert_array_equal(x.numpy(), image_tensor(np.ascontiguousarray(raw[:, ::-1, ::-1])).numpy())
    model = x * 2 - 1  # 256 -> 512 in the fixture: resize only, no padding
    got = resize_with_pad(flip_180(image_tensor(raw)), 512, 512, pad_value=0) * 2.0 - 1.0
    # basis: the fixture's images spread 2.4e-7 (fp64 vs fp32); the same kernel here, so 1e-6.
    np.testing.assert_allclose(got.numpy()[:, :, ::7, ::7], expected["model_images_stride7"][0, :1], atol=1e-6)
    assert model.shape[-1] == 256


def test_masks_euler_grid_and_noise():
    pad = torch.tensor([[True, True, False, True]])
    m = make_att_2d_masks(pad, torch.tensor([[0, 0, 0, 1]]))
    assert m[0, 0, 1] and not m[0, 0, 3] and m[0, 3, 0] and not m[0, 2, 2]
    assert time_grid(10)[0] == 1.0 and abs(time_grid(10)[-1] - 0.1) < 1e-12
    x = euler_sample(lambda x, t: torch.ones_like(x) * t[:, None], torch.zeros(2, 3), 2)  # -0.5*1 - 0.5*0.5
    np.testing.assert_allclose(x.numpy(), -0.75)
    a, b = chunk_noise(3, 10, (50, 32)), chunk_noise(3, 10, (50, 32))
    assert torch.equal(a, b) and not torch.equal(a, chunk_noise(3, 20, (50, 32)))
    assert not torch.equal(a, chunk_noise(4, 10, (50, 32)))


def test_read_config_checks_the_type(tmp_path):
    assert read_config(FIXTURE, "smolvla")["num_vlm_layers"] == 4
    with pytest.raises(UserError, match="'smolvla' policy, not 'pi05'"):
        read_config(FIXTURE, "pi05")
    with pytest.raises(UserError, match="lacks config.json"):
        read_config(tmp_path, "smolvla")


def test_strict_loader_refuses_missing_unexpected_and_misshaped_weights():
    def build():
        with parameters_on_meta():
            return nn.Sequential(nn.Linear(2, 3))
    good = {"m.0.weight": torch.ones(3, 2), "m.0.bias": torch.zeros(3), "m.head.weight": torch.ones(1)}
    model = build()
    report = assign_strict(model, good, prefix="m.", where="ckpt", ignored=["m.head.weight"])
    assert report.ignored == ("m.head.weight",) and model[0].weight.sum() == 6
    with pytest.raises(UserError, match="lacks 1 weight.*m.0.bias"):
        assign_strict(build(), {"m.0.weight": torch.ones(3, 2)}, prefix="m.", where="ckpt")
    with pytest.raises(UserError, match="does not have: m.extra"):
        assign_strict(build(), {**good, "m.extra": torch.ones(1)}, prefix="m.", where="ckpt", ignored=["m.head.weight"])
    with pytest.raises(UserError, match=r"m.0.bias has shape \(4,\)"):
        assign_strict(build(), {**good, "m.0.bias": torch.zeros(4)}, prefix="m.", where="ckpt", ignored=["m.head.weight"])
