"""Golden parity with the flower_tiny fixture (official FLOWER + Florence-2 remote code + IVRA overlay).

tests/fixtures/flower_tiny/README.md (copied from the shared fixture) documents how the arrays
were made. Tolerances are ``golden.FACTOR`` times the fixture's own float32 rounding per stage,
measured by running our model in float64 (benchmarks/golden_rounding.py). The text embeddings (a
lookup) and the preprocessed pixels (elementwise IEEE arithmetic on the same uint8) are exact.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from golden import FACTOR, assert_within_rounding

from libero_ivra.ivra import IVRAConfig, IVRAInjector, affinity_weights
from libero_ivra.policies.flower import load_flower, visual_patch_starts
from libero_ivra.policies.flower.modeling import Observation
from libero_ivra.policies.flower.sampling import euler_sample, time_grid

FIXTURE = Path(__file__).parent / "fixtures" / "flower_tiny"

#: |ours in float64 - fixture| per stage: the fixture's own float32 rounding.
ROUNDING = {
    "static_image_features": 4.9e-6, "wrist_image_features": 4.5e-6, "encoder_inputs_embeds": 4.9e-6,
    "encoder_hidden_states": 4.5e-6, "features": 3.9e-6, "context": 4.0e-6,
    "velocity_t1": 1.3e-5, "velocity_t1_shared_noise": 9.5e-6, "z_inputs": 4.2e-6, "velocities": 1.3e-5,
    "actions_unclamped": 4.4e-6, "actions": 3.7e-6,
    "ivra_corr_static": 6.6e-7, "ivra_corr_wrist": 5.4e-7, "ivra_features": 3.3e-6, "ivra_velocity_t1": 1.2e-5,
    "ivra_velocities": 1.2e-5, "ivra_actions_unclamped": 4.5e-6, "ivra_actions": 3.8e-6,
}

RELEASED_IVRA = IVRAConfig(enabled=True, layers=(-1,), position="output", lam=0.2, source="davit_keys", clip_negative=False)


@pytest.fixture(scope="module")
def model():
    m, report = load_flower(str(FIXTURE))
    assert report.unexpected == [] and report.computed == []
    return m


@pytest.fixture(scope="module")
def inputs():
    return dict(np.load(FIXTURE / "inputs.npz"))


@pytest.fixture(scope="module")
def expected():
    return dict(np.load(FIXTURE / "expected.npz"))


@pytest.fixture(scope="module")
def batch(model, inputs):
    images = torch.from_numpy(np.stack([inputs["static_uint8"], inputs["wrist_uint8"]], axis=1))
    ids = torch.from_numpy(inputs["input_ids"])[None].expand(3, -1)
    return model.preprocess(images), ids, torch.from_numpy(inputs["noise"])


def close(actual: torch.Tensor, expected: dict[str, np.ndarray], name: str) -> float:
    """Within ``golden.FACTOR`` times the fixture's rounding at stage ``name``."""
    return assert_within_rounding(actual, expected[name], ROUNDING[name])


def record_sampler(model, obs, noise):
    """z, t and v at each Euler step, and the unclamped result."""
    context = model.head.project_context(obs.features)
    zs, ts, vs = [], [], []

    def velocity(z, t):
        v = model.head(z, t, context, obs.mask)
        zs.append(z), ts.append(t), vs.append(v)
        return v

    final = euler_sample(velocity, noise, model.config.sampling_steps, clamp=False)
    return torch.stack(zs, 1), torch.stack(ts, 1), torch.stack(vs, 1), final


def test_preprocessing_and_flow_embedding(model, inputs, batch):
    pixels, _, _ = batch
    assert torch.equal(pixels[:, 0], torch.from_numpy(inputs["static_pixel_values"]))
    assert torch.equal(pixels[:, 1], torch.from_numpy(inputs["wrist_pixel_values"]))
    # <Flow>: the mean of the non-added embedding rows, exactly what the fixture's model used.
    assert torch.equal(model.flow_embedding, torch.from_numpy(inputs["prompt_embeds"]).reshape(-1))
    assert model.config.transform.size == 112 and model.grid() == 4


@torch.no_grad()
def test_encoder_path(model, batch, expected):
    pixels, ids, _ = batch
    tokens, _ = model.image_tokens(pixels)
    close(tokens[:, 0], expected, "static_image_features")
    close(tokens[:, 1], expected, "wrist_image_features")
    assert torch.equal(model.vlm.embed(ids[0]), torch.from_numpy(expected["text_embeds"]))
    embeds = model.sequence(tokens, ids)
    close(embeds, expected, "encoder_inputs_embeds")

    layer_inputs = []
    hooks = [layer.register_forward_pre_hook(lambda m, a: layer_inputs.append(a[0])) for layer in model.vlm.encoder.layers]
    try:
        obs = model.encode_observations(pixels, ids)
    finally:
        for h in hooks:
            h.remove()
    assert obs.mask is None
    close(torch.stack([*layer_inputs, obs.features], 1), expected, "encoder_hidden_states")
    close(obs.features, expected, "features")
    close(model.head.project_context(obs.features), expected, "context")


@torch.no_grad()
def test_flow_head_and_sampler(model, batch, expected):
    pixels, ids, noise = batch
    obs = model.encode_observations(pixels, ids)
    context = model.head.project_context(obs.features)
    close(model.head(noise, torch.ones(3), context), expected, "velocity_t1")
    shared = noise[:1].expand(3, -1, -1)
    close(model.head(shared, torch.ones(3), context), expected, "velocity_t1_shared_noise")

    zs, ts, vs, final = record_sampler(model, obs, noise)
    assert ts[0].tolist() == expected["t_values"].tolist() == time_grid(4)
    close(zs, expected, "z_inputs")
    close(vs, expected, "velocities")
    close(final, expected, "actions_unclamped")
    close(model(pixels, ids, noise), expected, "actions")


@torch.no_grad()
def test_batch_matches_single(model, batch, expected):
    pixels, ids, noise = batch
    for i in range(3):
        single = model(pixels[i : i + 1], ids[i : i + 1], noise[i : i + 1])
        assert_within_rounding(single[0], expected["actions"][i], ROUNDING["actions"])


@torch.no_grad()
def test_ivra_keys_from_the_same_vision_pass(model, batch, expected):
    pixels, _, _ = batch
    calls = []
    hook = model.vlm.vision_tower.register_forward_hook(lambda *a: calls.append(1))
    try:
        tokens, keys = model.image_tokens(pixels, "davit_keys")
    finally:
        hook.remove()
    assert len(calls) == 1  # both views of all samples, one vision pass, keys captured in it
    close(tokens[:, 0], expected, "static_image_features")
    unit = F.normalize(keys, dim=-1, eps=1e-6)
    corr = unit @ unit.transpose(-1, -2)
    close(corr[:, 0], expected, "ivra_corr_static")
    close(corr[:, 1], expected, "ivra_corr_wrist")


def overlay_features(model, pixels, ids, start: int) -> torch.Tensor:
    """Encoder features with the released IVRA setting mixing the span ``[start, start + 16)`` of every sample."""
    tokens, keys = model.image_tokens(pixels, "davit_keys")
    weights = affinity_weights(keys, clip_negative=False)
    injector = IVRAInjector(model.vlm.encoder.layers, RELEASED_IVRA)
    try:
        with injector.visual_tokens(torch.tensor([[start, start + 16]] * 3), weights):
            return model.vlm.encode(model.sequence(tokens, ids), None)
    finally:
        injector.remove()


@torch.no_grad()
def test_ivra_mixing_reproduces_the_released_overlay_on_its_spans(model, batch, expected):
    """With the released overlay's spans [0, N) and [N, 2N), our mixing reproduces its outputs."""
    pixels, ids, noise = batch
    features = overlay_features(model, pixels, ids, start=0)
    close(features, expected, "ivra_features")
    obs = Observation(features, None)
    zs, _, vs, final = record_sampler(model, obs, noise)
    close(vs[:, 0], expected, "ivra_velocity_t1")
    close(vs, expected, "ivra_velocities")
    close(final, expected, "ivra_actions_unclamped")
    close(model.sample(obs, noise), expected, "ivra_actions")


@torch.no_grad()
def test_a_span_shifted_by_one_token_fails_the_fixture(model, batch, expected):
    """A plausible wrong variant: the overlay's mixing one token later than the spans it was recorded with."""
    pixels, ids, _ = batch
    error = np.abs(overlay_features(model, pixels, ids, start=1).numpy() - expected["ivra_features"]).max()
    assert error > 100 * FACTOR * ROUNDING["ivra_features"], error


@torch.no_grad()
def test_ivra_fixed_spans_touch_exactly_the_patch_tokens(model, batch, expected):
    pixels, ids, noise = batch
    model.configure_ivra(RELEASED_IVRA)
    try:
        features = model.encode_observations(pixels, ids).features.numpy()
    finally:
        model.configure_ivra(IVRAConfig())
    changed = np.nonzero(np.abs(features - expected["features"]).max(axis=(0, 2)) > 1e-4)[0].tolist()
    assert visual_patch_starts(4, 2) == [1, 18]
    assert changed == list(range(1, 17)) + list(range(18, 34))
    # Off again: back to the plain features.
    close(model.encode_observations(pixels, ids).features, expected, "features")
