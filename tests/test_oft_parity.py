"""Golden parity with the official OpenVLA-OFT code (tests/fixtures/oft_tiny, see its README).

Float32 on the CPU, one sample per forward as the reference runs. Tolerances are ``golden.FACTOR``
times the fixture's own float32 rounding per stage, measured by running our model in float64
(benchmarks/golden_rounding.py). Exact: the robot state, its normalisation, the pixel values, the
un-normalisation arithmetic and the gripper commands.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from golden import FACTOR, assert_close_uint8, assert_within_rounding, golden_checkpoint

from libero_ivra.policies.oft import OFTPolicy, load_oft
from libero_ivra.policies.oft.actions import (
    normalize_proprio, proprio_state, quat2axisangle, suite_statistics, unnormalize_actions,
)
from libero_ivra.policies.oft.loading import load_statistics
from libero_ivra.policies.openvla.actions import postprocess_gripper, resolve_unnorm_key
from libero_ivra.policies.prismatic.observation import center_crop, jpeg_round_trip, lanczos_resize
from libero_ivra.policies.prismatic.processing import EMPTY_PIECE, ImageProcessor, PrismaticProcessor
from libero_ivra.presets import load_policy_preset

FIXTURE = Path(__file__).parent / "fixtures" / "oft_tiny"
FILES = ("config.json", "model.safetensors", "dataset_statistics.json", "preprocessor_config.json",
         "action_head--50000_checkpoint.pt", "proprio_projector--50000_checkpoint.pt")
STATE = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
SAMPLES = range(3)
CAMERAS = {"agentview": "agentview", "robot0_eye_in_hand": "wrist"}  # camera -> the fixture's array name

#: |ours in float64 - fixture| per stage: the fixture's own float32 rounding.
ROUNDING = {
    "vision_features": 5.7e-6, "proprio_token": 1.7e-7, "inputs_embeds": 2.6e-6, "llm_layer_outputs": 1.4e-4,
    "actions_hidden_states": 3.9e-5, "normalized_actions": 1.8e-5, "actions": 1.3e-5,
    "causal_normalized_actions": 1.6e-5,
}

pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return golden_checkpoint(FIXTURE, FILES, tmp_path_factory.mktemp("oft_golden"))


@pytest.fixture(scope="module")
def inputs() -> dict[str, np.ndarray]:
    return dict(np.load(FIXTURE / "inputs.npz"))


@pytest.fixture(scope="module")
def expected() -> dict[str, np.ndarray]:
    return dict(np.load(FIXTURE / "expected.npz"))


@pytest.fixture(scope="module")
def stats(checkpoint):
    """The goal suite's (action, proprio) statistics, found as a run finds them (``_no_noops`` fallback)."""
    statistics = load_statistics(checkpoint)
    return suite_statistics(statistics, resolve_unnorm_key(statistics, "libero_goal"))


def run_alone(model, inputs, expected, output_hidden_states=False):
    """Each sample in a forward of its own; the layer outputs (before the final norm) when asked."""
    ids = torch.from_numpy(inputs["input_ids"])  # the processor's ids: "▁" (29871) not yet appended
    proprio = torch.from_numpy(expected["proprio_normalized"]).float()
    outputs, layer_outputs = [], []
    for s in SAMPLES:
        captured = []
        hooks = [layer.register_forward_hook(lambda _m, _a, out: captured.append(out))
                 for layer in model.language_model.model.layers] if output_hidden_states else []
        try:
            outputs.append(model([ids], torch.from_numpy(inputs["pixel_values"][s : s + 1]), proprio[s : s + 1],
                                 output_hidden_states=output_hidden_states))
        finally:
            for hook in hooks:
                hook.remove()
        layer_outputs.append(torch.stack(captured, dim=1) if captured else None)
    return outputs, layer_outputs


def test_proprio_is_the_eval_state_normalised(inputs, expected, stats):
    states = np.stack([proprio_state({k: inputs[k][s] for k in STATE}) for s in SAMPLES])
    np.testing.assert_array_equal(states, inputs["state"])  # robosuite's quat2axisangle, bit for bit
    _, proprio_stats = stats
    normalized = np.stack([normalize_proprio(state, proprio_stats) for state in states])
    np.testing.assert_array_equal(normalized, expected["proprio_normalized"])
    assert (np.abs(normalized[2]) == 1).any()  # the synthetic sample lies outside q01..q99: clipped


def test_unnormalisation_is_the_reference_arithmetic(expected, stats):
    """Bit for bit: q99 - q01 + 1e-8 (OpenVLA's has no 1e-8), and ``a + 1`` in float32 as there."""
    action_stats, _ = stats
    actions = unnormalize_actions(expected["normalized_actions"], action_stats)
    np.testing.assert_array_equal(actions, expected["actions"])
    np.testing.assert_array_equal(postprocess_gripper(actions), expected["actions_env"])
    np.testing.assert_array_equal(actions[..., 6], expected["normalized_actions"][..., 6])  # the gripper is unmasked


def test_quat2axisangle_clips_w_and_does_not_wrap_the_angle():
    np.testing.assert_array_equal(quat2axisangle(np.array([0.0, 0.0, 0.0, 1.0])), np.zeros(3))
    np.testing.assert_array_equal(quat2axisangle(np.array([0.0, 0.0, 0.0, 1.0 + 1e-9])), np.zeros(3))
    half = 0.75 * np.pi  # a 1.5 pi turn about z: 2 acos(w), not the equivalent -0.5 pi
    np.testing.assert_allclose(quat2axisangle(np.array([0.0, 0.0, np.sin(half), np.cos(half)])), [0, 0, 1.5 * np.pi])


@pytest.mark.parametrize("camera", CAMERAS.values())
def test_image_pipeline_matches_the_reference(inputs, camera):
    """Rotation, JPEG round trip and lanczos3 within the OpenVLA pipeline's tolerance; the crop exact."""
    for s in SAMPLES:
        rotated = inputs[f"env_{camera}_uint8"][s][::-1, ::-1]
        assert_close_uint8(lanczos_resize(jpeg_round_trip(rotated)), inputs[f"resized_{camera}_uint8"][s])
        np.testing.assert_array_equal(center_crop(inputs[f"resized_{camera}_uint8"][s]), inputs[f"cropped_{camera}_uint8"][s])


def test_pixel_values_exact_from_the_cropped_images(checkpoint, inputs):
    processor = ImageProcessor.from_pretrained(checkpoint)  # preprocessor_config.json's bf16-rounded statistics
    images = [inputs[f"cropped_{camera}_uint8"][s] for s in SAMPLES for camera in CAMERAS.values()]
    pixel_values = processor(images).reshape(3, 12, 224, 224)
    np.testing.assert_array_equal(pixel_values.numpy(), inputs["pixel_values"])


@pytest.fixture(scope="module")
def model(checkpoint):
    return load_oft(checkpoint)


@pytest.fixture(scope="module")
def alone(model, inputs, expected):
    return run_alone(model, inputs, expected, output_hidden_states=True)


def test_vision_features_and_proprio_token_match(model, inputs, expected):
    with torch.inference_mode():
        features, _ = model.vision_backbone(torch.from_numpy(inputs["pixel_values"]))
        token = model.proprio_projector(torch.from_numpy(expected["proprio_normalized"]).float())
    assert_within_rounding(features, expected["vision_features"], ROUNDING["vision_features"])
    assert_within_rounding(token, expected["proprio_token"], ROUNDING["proprio_token"])


def test_sequence_layout_and_inputs_embeds_match(model, alone, expected):
    outputs, _ = alone
    embeds = torch.cat([out.hidden_states[0] for out in outputs]).numpy()
    assert_within_rounding(embeds, expected["inputs_embeds"], ROUNDING["inputs_embeds"])
    placeholders, head_rows = expected["segment_bounds"][5], expected["segment_bounds"][7]
    assert not embeds[:, placeholders[0] : placeholders[1]].any()  # exact zeros
    np.testing.assert_array_equal(head_rows, [535, 591])
    for out in outputs:
        final = out.hidden_states[-1]  # after the final norm
        torch.testing.assert_close(out.actions_hidden_states, final[:, head_rows[0] : head_rows[1]], rtol=0, atol=0)


def test_layer_outputs_and_chunk_match(alone, expected, stats):
    outputs, layer_outputs = alone
    assert_within_rounding(torch.cat(layer_outputs), expected["llm_layer_outputs"], ROUNDING["llm_layer_outputs"])
    hidden = torch.cat([out.actions_hidden_states for out in outputs])
    assert_within_rounding(hidden, expected["actions_hidden_states"], ROUNDING["actions_hidden_states"])
    normalized = torch.cat([out.normalized_actions for out in outputs]).numpy()
    assert_within_rounding(normalized, expected["normalized_actions"], ROUNDING["normalized_actions"])
    action_stats, _ = stats
    actions = unnormalize_actions(normalized, action_stats)
    assert_within_rounding(actions, expected["actions"], ROUNDING["actions"])
    env_actions = postprocess_gripper(actions)
    np.testing.assert_array_equal(env_actions[..., 6], expected["actions_env"][..., 6])  # gripper signs
    assert_within_rounding(env_actions[..., :6], expected["actions_env"][..., :6], ROUNDING["actions"])


def test_a_causal_build_fails_the_fixture(checkpoint, inputs, expected):
    """Stock transformers' (and the reference's eager) causal attention: what the fixture rules out."""
    outputs, _ = run_alone(load_oft(checkpoint, bidirectional=False), inputs, expected)
    normalized = torch.cat([out.normalized_actions for out in outputs]).numpy()
    error = np.abs(normalized - expected["normalized_actions"]).max()  # 1.38 in the fixture
    assert error > 100 * FACTOR * ROUNDING["normalized_actions"], error
    assert_within_rounding(normalized, expected["causal_normalized_actions"], ROUNDING["causal_normalized_actions"])


class FixtureTokenizer:
    """The Llama-2 tokenizer on the fixture's one prompt (its files do not ship with the fixture)."""

    unk_token_id = 0

    def __init__(self, prompt: str, ids: np.ndarray) -> None:
        self.prompt, self.ids = prompt, [int(i) for i in ids]

    def __call__(self, text: str, add_special_tokens: bool = True) -> dict:
        assert text == self.prompt and add_special_tokens
        return {"input_ids": list(self.ids)}

    def convert_tokens_to_ids(self, token: str) -> int:
        return 29871 if token == EMPTY_PIECE else self.unk_token_id


def test_policy_from_environment_frames(checkpoint, model, inputs, expected, stats):
    """The user's path: rotated frames and robot state in, env actions out, in one strict batch.

    The JPEG and lanczos3 steps differ from TensorFlow's by one level on a few pixels (above),
    which moves this tiny random model's continuous actions by up to 7.9e-3 (measured); the
    gripper commands are identical.
    """
    processor = PrismaticProcessor(FixtureTokenizer(str(inputs["prompt"]), inputs["input_ids"]),
                                   ImageProcessor.from_pretrained(checkpoint))
    action_stats, proprio_stats = stats
    policy = OFTPolicy(model, processor, load_policy_preset("oft").protocol, unnorm_key="libero_goal_no_noops",
                       action_stats=action_stats, proprio_stats=proprio_stats)
    frames = [{**{camera: inputs[f"env_{name}_uint8"][s][::-1, ::-1] for camera, name in CAMERAS.items()},
               **{k: inputs[k][s] for k in STATE}} for s in SAMPLES]
    actions = policy.predict_chunks(list(SAMPLES), frames, [str(inputs["task_description"])] * 3)
    assert actions.shape == (3, 8, 7) and actions.dtype == np.float64
    np.testing.assert_array_equal(actions[..., 6], expected["actions_env"][..., 6])
    np.testing.assert_allclose(actions[..., :6], expected["actions_env"][..., :6], rtol=0, atol=1e-2)
