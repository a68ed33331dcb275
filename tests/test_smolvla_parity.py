"""SmolVLA against the official LeRobot code (fixture smolvla_tiny: lerobot 0.4.4, float32, CPU).

Tolerances: TOLERANCE_FACTOR x the fixture's own float32 rounding of each stage (its README's
max |fp64 - fp32|, read from fixture_meta.json), since another CPU's float32 kernels round
differently by amounts of that order; measured here: every stage bit-identical on this CPU.
Each of the README's eight wrong variants is applied to this implementation as the same one-line
edit: it must reproduce the variant's stored chunk, and that chunk must miss the expected one
by >= 100x the chunk tolerance.
"""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from libero_ivra.policies.lerobot import flip_180, image_tensor, time_grid
from libero_ivra.policies.smolvla import modeling
from libero_ivra.policies.smolvla.loading import load_smolvla

FIXTURE = Path(__file__).parent / "fixtures" / "smolvla_tiny"
#: 10x the fixture's fp64-vs-fp32 spread: the README suggests 20-100x, but the smallest wrong variant
#: (state token visible, 0.0144 on the chunk) must still miss by >= 100x the chunk tolerance
#: (10 x 1.16e-5 = 1.16e-4 -> 124x).
TOLERANCE_FACTOR = 10


@pytest.fixture(scope="module")
def fixture():
    meta = json.loads((FIXTURE / "fixture_meta.json").read_text())
    return np.load(FIXTURE / "inputs.npz"), np.load(FIXTURE / "expected.npz"), meta["fp64_minus_fp32_max_abs"]


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return load_smolvla(FIXTURE).model


def tol(spread, key, index=None):
    value = spread[key] if index is None else spread[key][index]
    return TOLERANCE_FACTOR * value


def sample_inputs(inputs, expected, i):
    images = [flip_180(image_tensor(inputs[k][i:i + 1])) for k in ("env_agentview_image_uint8", "env_eye_in_hand_image_uint8")]
    state = torch.from_numpy(expected["state_padded"][i:i + 1])
    return (images, torch.from_numpy(inputs["lang_tokens"][i:i + 1]), torch.from_numpy(inputs["lang_attention_mask"][i:i + 1]),
            state, torch.from_numpy(inputs["noise"][i:i + 1]))


def batch_inputs(inputs, expected):
    images = [flip_180(image_tensor(inputs[k])) for k in ("env_agentview_image_uint8", "env_eye_in_hand_image_uint8")]
    return (images, torch.from_numpy(inputs["batched_lang_tokens"]), torch.from_numpy(inputs["batched_lang_attention_mask"]),
            torch.from_numpy(expected["state_padded"]), torch.from_numpy(inputs["noise"]))


@pytest.fixture(scope="module")
def stages(fixture, model):
    """Every stage of the three samples, computed step by step as the reference's functions run."""
    inputs, expected, _ = fixture
    out = []
    with torch.inference_mode():
        for i in range(3):
            images, tokens, mask, state, noise = sample_inputs(inputs, expected, i)
            model_images, masks = model.prepare_images(images)
            embs, pad, att, features = model.embed_prefix(model_images, masks, tokens, mask, state)
            connector = [model.vlm_with_expert.vlm.model.connector(f) for f in features]
            cache = model.prefix_pass(embs, pad, att, keep_hidden=True)
            final_norm = model.vlm_with_expert.text_model.norm(cache.hidden[-1])
            expert_hidden = []
            t0 = torch.tensor([1.0])
            suffix0 = model.embed_suffix(noise, t0)
            model.expert_pass(suffix0, cache, keep_hidden=expert_hidden)
            x, xs, vs = noise, [], []
            for t in time_grid(model.config.num_steps):
                v = model.velocity(x, torch.tensor(t, dtype=torch.float32).expand(1), cache)
                xs.append(x)
                vs.append(v)
                x = x + (-1.0 / model.config.num_steps) * v
            chunk = model.sample_actions(images, tokens, mask, state, noise)
            out.append(dict(images=model_images, features=features, connector=connector, embs=embs, pad=pad, att=att,
                            cache=cache, final_norm=final_norm, suffix0=suffix0, expert_hidden=expert_hidden,
                            xs=xs, vs=vs, loop_chunk=x, chunk=chunk))
    return out


def close(actual, desired, atol):
    np.testing.assert_allclose(np.asarray(actual, dtype=np.float64), np.asarray(desired, dtype=np.float64), rtol=0, atol=atol)


@pytest.mark.parametrize("i", range(3))
def test_images_vision_and_prefix(fixture, stages, i):
    _, expected, spread = fixture
    s = stages[i]
    for cam in range(2):
        img = s["images"][cam][0].numpy()
        close(img[:, ::7, ::7], expected["model_images_stride7"][i, cam], tol(spread, "model_images"))
        close(img[:, 96:160, 200:264], expected["model_images_crop_r96_160_c200_264"][i, cam], tol(spread, "model_images"))
        close(img.astype(np.float64).sum(-1), expected["model_images_row_sums"][i, cam], 512 * tol(spread, "model_images"))
        close(s["features"][cam][0], expected["vision_last_hidden_state"][i, cam], tol(spread, "vision_last_hidden_state"))
        close(s["connector"][cam][0], expected["connector_out_unscaled"][i, cam], tol(spread, "connector_out_unscaled"))
    close(s["embs"][0], expected["prefix_embs"][i], tol(spread, "prefix_embs"))
    # Masks and markers are integers and booleans: exact.
    np.testing.assert_array_equal(s["pad"][0].numpy(), expected["prefix_pad_masks"][i])
    np.testing.assert_array_equal(s["att"][0].numpy().astype(int), expected["prefix_att_masks"][i].astype(int))
    att2d = modeling.make_att_2d_masks(s["pad"], s["att"])[0].numpy()
    np.testing.assert_array_equal(att2d, expected["prefix_att_2d"][i])
    np.testing.assert_array_equal(modeling.position_ids(s["pad"])[0].numpy(), expected["prefix_position_ids"][i])


@pytest.mark.parametrize("i", range(3))
def test_every_vlm_layer_and_the_kv_cache(fixture, stages, i):
    _, expected, spread = fixture
    cache = stages[i]["cache"]
    assert len(cache.hidden) == 5
    for layer in range(5):
        close(cache.hidden[layer][0], expected["vlm_prefix_hidden"][i, layer], tol(spread, "vlm_prefix_hidden_per_layer", layer))
    close(stages[i]["final_norm"][0], expected["vlm_prefix_final_norm"][i], tol(spread, "vlm_prefix_hidden_per_layer", 4))
    for layer in range(4):
        close(cache.keys[layer][0], expected["prefix_kv_keys"][i, layer], tol(spread, "prefix_kv_keys"))
        close(cache.values[layer][0], expected["prefix_kv_values"][i, layer], tol(spread, "prefix_kv_values"))


@pytest.mark.parametrize("i", range(3))
def test_expert_every_velocity_the_chunk_and_the_env_actions(fixture, stages, i, model):
    inputs, expected, spread = fixture
    s = stages[i]
    close(s["suffix0"][0], expected["suffix_embs_step0"][i], tol(spread, "suffix_embs_step0"))
    for layer in range(5):
        close(s["expert_hidden"][layer][0], expected["expert_hidden_step0"][i, layer],
              tol(spread, "expert_hidden_step0_per_layer", layer))
    close(s["vs"][0][0], expected["velocity_step0"][i], tol(spread, "velocity_step0"))
    for step in range(10):
        close(s["xs"][step][0], expected["flow_x_t"][i, step], tol(spread, "chunk_normalized_padded_all_dims"))
        close(s["vs"][step][0], expected["flow_v_t"][i, step], tol(spread, "flow_v_t_per_step", step))
    assert torch.equal(s["loop_chunk"], s["chunk"])  # sample_actions is exactly that loop
    close(s["chunk"][0], expected["chunk_normalized_padded"][i], tol(spread, "chunk_normalized_padded_all_dims"))
    from libero_ivra.policies.lerobot import read_processors
    unnorm = read_processors(FIXTURE).unnormalizer
    actions = unnorm.unnormalize("action", s["chunk"][0, :, :7])
    close(actions, expected["chunk_unnormalized"][i], tol(spread, "chunk_unnormalized"))
    close(actions[:10], expected["env_actions"][i], tol(spread, "env_actions") * 10)  # env_actions spread is of |x| <= 1.6


def _patched(monkeypatch, name):
    """Apply README variant ``name`` to this implementation, as the same one-line edit."""
    m = modeling
    if name == "suffix_bidirectional":
        real = m.make_att_2d_masks
        def masks(pad, markers):
            if markers.shape[1] == 50 and bool(markers.all()):  # the suffix: pi0's [1, 0, ..., 0]
                markers = torch.zeros_like(markers)
                markers[:, 0] = 1
            return real(pad, markers)
        monkeypatch.setattr(m, "make_att_2d_masks", masks)
    elif name in ("prefix_causal", "state_token_visible_to_prefix"):
        real = m.make_att_2d_masks
        def masks(pad, markers):
            if markers.shape[1] != 50:  # the prefix
                markers = torch.ones_like(markers) if name == "prefix_causal" else torch.zeros_like(markers)
            return real(pad, markers)
        monkeypatch.setattr(m, "make_att_2d_masks", masks)
    elif name == "no_sqrt_hidden_embedding_scale":
        monkeypatch.setattr(m, "scale_image_embedding", lambda e: e)
        monkeypatch.setattr(m, "scale_language_embedding", lambda e: e)
    elif name == "rope_base_from_config_100000":
        real = m.apply_rope
        monkeypatch.setattr(m, "apply_rope", lambda x, p: real(x, p, max_wavelength=100_000.0))
    elif name == "cross_attn_query_positions_not_reset":
        monkeypatch.setattr(m, "cross_attention_positions", lambda p: p)
    elif name == "time_ascending_0_to_1":
        def ascending(velocity, noise, steps):
            x = noise
            for k in range(steps):
                x = x + (1.0 / steps) * velocity(x, torch.tensor(k / steps, dtype=torch.float32).expand(x.shape[0]))
            return x
        monkeypatch.setattr(m, "euler_sample", ascending)
    elif name == "images_not_scaled_to_minus1_1":
        real = m.SmolVLA.prepare_images
        monkeypatch.setattr(m.SmolVLA, "prepare_images",
                            lambda self, images: ([(x + 1.0) / 2.0 for x in real(self, images)[0]], real(self, images)[1]))


VARIANTS = ["suffix_bidirectional", "no_sqrt_hidden_embedding_scale", "prefix_causal", "state_token_visible_to_prefix",
            "rope_base_from_config_100000", "cross_attn_query_positions_not_reset", "time_ascending_0_to_1",
            "images_not_scaled_to_minus1_1"]


@pytest.mark.parametrize("name", VARIANTS)
def test_each_wrong_variant_is_rejected(fixture, model, monkeypatch, name):
    inputs, expected, spread = fixture
    chunk_tol = tol(spread, "chunk_normalized")
    variant = expected[f"variant_{name}_chunk_normalized"]
    assert np.abs(variant - expected["chunk_normalized"]).max() >= 100 * chunk_tol
    _patched(monkeypatch, name)
    with torch.inference_mode():  # the three samples as one batch (all prompts have 12 tokens: no padding)
        got = model.sample_actions(*batch_inputs(inputs, expected))[:, :, :7].numpy()
    close(got, variant, chunk_tol)  # the edit here is the reference's edit: it reproduces the variant's chunks
    assert np.abs(got - expected["chunk_normalized"]).max() >= 100 * chunk_tol


def test_batched_chunks_match_the_reference_batch(fixture, model):
    inputs, expected, spread = fixture
    with torch.inference_mode():
        got = model.sample_actions(*batch_inputs(inputs, expected))
    close(got, expected["batched_chunk_normalized_padded"], tol(spread, "chunk_normalized_padded_all_dims"))
