"""Batched greedy decoding and IVRA on the tiny random checkpoint."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from libero_ivra.errors import UserError
from libero_ivra.presets import IVRAConfig
from libero_ivra.policies.openvla import OpenVLA, load_openvla, make_tiny_checkpoint
from libero_ivra.policies.prismatic.processing import PrismaticProcessor

INSTRUCTIONS = [
    "open the middle drawer of the cabinet",
    "put the bowl on the stove",
    "turn on the stove",
]
IVRA = IVRAConfig(enabled=True, layers=(20,), position="P0", lam=0.3, source="dino:-2")


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_tiny_checkpoint(tmp_path_factory.mktemp("openvla_tiny_decoding"))


@pytest.fixture(scope="module")
def loaded(tiny) -> OpenVLA:
    return load_openvla(tiny)


@pytest.fixture()
def model(loaded) -> OpenVLA:
    """The shared model, IVRA detached after each test."""
    yield loaded
    loaded.configure_ivra(None)


@pytest.fixture(scope="module")
def batch(tiny):
    processor = PrismaticProcessor.from_pretrained(tiny)
    rng = np.random.default_rng(7)
    images = [rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for _ in INSTRUCTIONS]
    return processor.input_ids(INSTRUCTIONS), processor.pixel_values(images)


@pytest.fixture(scope="module")
def plain_tokens(loaded, batch) -> np.ndarray:
    return loaded.predict_tokens(*batch).numpy()


def alone(model: OpenVLA, ids, pixel_values) -> np.ndarray:
    return np.concatenate([model.predict_tokens([i], pixel_values[b : b + 1]).numpy() for b, i in enumerate(ids)])


def test_prompts_differ_in_length(batch):
    ids, _ = batch
    assert len({len(i) for i in ids}) == len(ids)


def test_tokens_are_action_tokens_and_vary(plain_tokens):
    tokens = plain_tokens
    assert tokens.shape == (3, 7) and tokens.dtype == np.int64
    assert ((tokens >= 31744) & (tokens < 32000)).all()
    assert len({tuple(row) for row in tokens}) == 3


def test_batch_equals_each_sample_alone(model, batch, plain_tokens):
    np.testing.assert_array_equal(plain_tokens, alone(model, *batch))


def test_batch_equals_each_sample_alone_with_ivra(model, batch):
    """Each sample's visual span starts after its own BOS, wherever left padding puts it."""
    model.configure_ivra(IVRA)
    np.testing.assert_array_equal(model.predict_tokens(*batch).numpy(), alone(model, *batch))


def test_padded_tensor_with_mask_equals_list(model, batch, plain_tokens):
    ids, pixel_values = batch
    width = max(len(i) for i in ids)
    left = torch.full((len(ids), width), 32000)
    right = torch.full((len(ids), width), 32000)
    mask_left = torch.zeros(len(ids), width, dtype=torch.long)
    mask_right = torch.zeros(len(ids), width, dtype=torch.long)
    for b, i in enumerate(ids):
        left[b, width - len(i) :], mask_left[b, width - len(i) :] = i, 1
        right[b, : len(i)], mask_right[b, : len(i)] = i, 1
    expected = plain_tokens
    np.testing.assert_array_equal(model.predict_tokens(left, pixel_values, attention_mask=mask_left).numpy(), expected)
    np.testing.assert_array_equal(model.predict_tokens(right, pixel_values, attention_mask=mask_right).numpy(), expected)


def test_empty_token_is_appended_only_when_missing(model, batch, plain_tokens):
    ids, pixel_values = batch
    assert all(int(i[-1]) == model.empty_token_id for i in ids)
    stripped = [i[:-1] for i in ids]
    np.testing.assert_array_equal(model.predict_tokens(stripped, pixel_values).numpy(), plain_tokens)


def test_ivra_lambda_zero_is_bit_identical_to_off(model, batch):
    ids, pixel_values = batch
    off = model(ids, pixel_values, output_hidden_states=True, logits_to_keep=1)
    model.configure_ivra(IVRAConfig(enabled=True, layers=(20,), lam=0.0, source="dino:-2"))
    zero = model(ids, pixel_values, output_hidden_states=True, logits_to_keep=1)
    assert torch.equal(off.logits, zero.logits)
    assert all(torch.equal(a, b) for a, b in zip(off.hidden_states, zero.hidden_states))


@pytest.mark.parametrize("source", ["dino:-2", "dino:0", "siglip:-2"])
def test_ivra_changes_the_actions(model, batch, plain_tokens, source):
    off = model.decode_actions(plain_tokens, "libero_goal")
    model.configure_ivra(IVRAConfig(enabled=True, layers=(20,), lam=0.3, source=source))
    on = model.predict_action(*batch, unnorm_key="libero_goal")
    assert on.shape == (3, 7) and not np.array_equal(off, on)


def test_detaching_ivra_restores_the_model(model, batch, plain_tokens):
    model.configure_ivra(IVRA)
    model.configure_ivra(None)
    np.testing.assert_array_equal(model.predict_tokens(*batch).numpy(), plain_tokens)


@pytest.mark.parametrize(
    "config, message",
    [
        (IVRAConfig(enabled=True, layers=(40,), source="dino:-2"), "out of range"),
        (IVRAConfig(enabled=True, layers=(20,), source="dino:9"), "3 blocks"),
        (IVRAConfig(enabled=True, layers=(20,), source="clip:1"), "'dino:K' or 'siglip:K'"),
    ],
)
def test_bad_ivra_settings_are_user_errors(model, config, message):
    with pytest.raises(UserError, match=message):
        model.configure_ivra(config)
