"""Golden parity with the official OpenVLA HF code (tests/fixtures/openvla_tiny, see its README).

Tolerances are ``golden.FACTOR`` times the fixture's own float32 rounding per stage, measured by running
our model in float64 (benchmarks/golden_rounding.py; the larger of sdpa and eager). Tokens, actions and
pixel values are exact: integers, a lookup of them, and elementwise IEEE arithmetic.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from golden import FACTOR, assert_within_rounding, golden_checkpoint

from libero_ivra.policies.openvla import OpenVLA, load_openvla
from libero_ivra.policies.prismatic.processing import DEFAULT_MEANS, DEFAULT_STDS, ImageProcessor

FIXTURE = Path(__file__).parent / "fixtures" / "openvla_tiny"

#: |ours in float64 - fixture| per stage: the fixture's own float32 rounding.
ROUNDING = {
    "vision_features_first4": 3.9e-6,
    "projector_features_first4": 2.1e-6,
    "last_position_logits": 8.4e-5,
    "llm_hidden_states_layer0_input_img0": 1.4e-6,
    "llm_hidden_states_layer1_input_img0": 1.5e-5,
    "step_action_logits": 1.4e-4,
}


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    names = ("config.json", "model.safetensors", "dataset_statistics.json", "generation_config.json")
    return golden_checkpoint(FIXTURE, names, tmp_path_factory.mktemp("openvla_golden"))


@pytest.fixture(scope="module")
def model(checkpoint) -> OpenVLA:
    return load_openvla(checkpoint)


@pytest.fixture(scope="module")
def inputs() -> dict[str, np.ndarray]:
    return dict(np.load(FIXTURE / "inputs.npz"))


@pytest.fixture(scope="module")
def expected() -> dict[str, np.ndarray]:
    return dict(np.load(FIXTURE / "expected.npz"))


def test_config_defaults_are_transformers_4_40_1(model):
    text = model.language_model.config
    assert text.rms_norm_eps == 1e-6
    assert text.max_position_embeddings == 2048
    assert text.rope_parameters["rope_theta"] == 10000.0
    assert text.hidden_act == "silu" and not text.attention_bias and not text.tie_word_embeddings
    assert (text.bos_token_id, text.eos_token_id, text.pad_token_id) == (1, 2, 32000)
    assert model.config.action_vocab_size == 32000
    assert model.language_model.lm_head.weight.data_ptr() != model.language_model.model.embed_tokens.weight.data_ptr()


def test_tokens_and_actions_match(model, inputs, expected):
    ids = torch.from_numpy(inputs["input_ids"])[None].repeat(4, 1)  # no empty token: predict appends it
    pixel_values = torch.from_numpy(inputs["pixel_values"])
    np.testing.assert_array_equal(model.predict_tokens(ids, pixel_values).numpy(), expected["generated_tokens"])
    actions = model.predict_action(ids, pixel_values, unnorm_key="libero_goal")
    np.testing.assert_allclose(actions, expected["actions"], rtol=0, atol=1e-12)


def test_vision_and_projector_features_match(model, inputs, expected):
    with torch.inference_mode():
        features, _ = model.vision_backbone(torch.from_numpy(inputs["pixel_values"]))
        projected = model.projector(features)
    for name, actual in (("vision_features_first4", features[:, :4]), ("projector_features_first4", projected[:, :4])):
        assert_within_rounding(actual, expected[name], ROUNDING[name])


@pytest.mark.parametrize("attn_implementation", ["sdpa", "eager"])
def test_logits_and_hidden_states_match(checkpoint, inputs, expected, attn_implementation):
    model = load_openvla(checkpoint, attn_implementation=attn_implementation)
    ids = torch.from_numpy(inputs["input_ids_with_29871"])[None].repeat(4, 1)
    out = model(ids, torch.from_numpy(inputs["pixel_values"]), output_hidden_states=True, logits_to_keep=1)
    assert out.hidden_states[0].shape == (4, 278, 64) and out.logits.shape == (4, 1, 32064)
    for name, actual in (("last_position_logits", out.logits[:, -1]),
                         ("llm_hidden_states_layer0_input_img0", out.hidden_states[0][0]),
                         ("llm_hidden_states_layer1_input_img0", out.hidden_states[1][0])):
        assert_within_rounding(actual, expected[name], ROUNDING[name])


def test_step_action_logits_match(model, inputs, expected):
    """The cached decode steps see what the reference's steps see (teacher-forced on its tokens)."""
    tokens = expected["generated_tokens"]
    ids = np.concatenate([np.tile(inputs["input_ids_with_29871"], (4, 1)), tokens[:, :-1]], axis=1)
    out = model(torch.from_numpy(ids), torch.from_numpy(inputs["pixel_values"]), logits_to_keep=7)
    steps = out.logits[:, :, 31744:32000].numpy()
    assert_within_rounding(steps, expected["step_action_logits"], ROUNDING["step_action_logits"])


def test_processor_pixel_values_match(inputs):
    pixel_values = ImageProcessor()(list(inputs["images_uint8"]))
    assert pixel_values.dtype == torch.float32 and pixel_values.shape == (4, 6, 224, 224)
    np.testing.assert_array_equal(pixel_values.numpy(), inputs["pixel_values"])  # 256 -> 224: the resize acts


def test_imagenet_statistics_on_the_siglip_half_fail_the_fixture(model, inputs, expected):
    """A plausible wrong variant: both backbones normalised with DINOv2's ImageNet statistics."""
    wrong = ImageProcessor(means=(DEFAULT_MEANS[0],) * 2, stds=(DEFAULT_STDS[0],) * 2)(list(inputs["images_uint8"]))
    ids = torch.from_numpy(inputs["input_ids_with_29871"])[None].repeat(4, 1)
    logits = model(ids, wrong, logits_to_keep=1).logits[:, -1].detach().numpy()
    error = np.abs(logits - expected["last_position_logits"]).max()
    assert error > 100 * FACTOR * ROUNDING["last_position_logits"], error
