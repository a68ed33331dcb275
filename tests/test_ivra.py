"""IVRA: the affinity and mix against the formulas, and the injector inside real transformer blocks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from torch import nn
from transformers import BartConfig, BartModel, LlamaConfig, LlamaForCausalLM

from libero_ivra import ivra
from libero_ivra.ivra import IVRAInjector, affinity_weights, ivra_mix
from libero_ivra.presets import POSITIONS, IVRAConfig

EPS = 1e-6
N_PATCHES = 8


# Independent references, straight from the formulas.


def reference_weights(features: np.ndarray, clip_negative: bool) -> np.ndarray:
    f = features.astype(np.float64)
    unit = f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), EPS)
    cosine = unit @ np.swapaxes(unit, -1, -2)
    if clip_negative:
        positive = np.maximum(cosine, 0.0)
        return positive / positive.sum(-1, keepdims=True)
    return cosine / np.maximum(cosine.sum(-1, keepdims=True), EPS)


def reference_mix(tokens: np.ndarray, weights: np.ndarray, lam: float) -> np.ndarray:
    v = tokens.astype(np.float64)
    return (1 - lam) * v + lam * (weights.astype(np.float64) @ v)


def mix_spans_by_hand(hidden: torch.Tensor, starts: torch.Tensor, weights: torch.Tensor, lam: float) -> torch.Tensor:
    """Mix each image's span separately, one sample and one image at a time."""
    out = hidden.clone()
    n = weights.shape[-1]
    for b in range(hidden.shape[0]):
        for v, s in enumerate(starts[b].tolist()):
            span = hidden[b, s : s + n]
            out[b, s : s + n] = (1 - lam) * span + lam * (weights[b, v] @ span)
    return out


def all_hooks(model: nn.Module) -> int:
    return sum(len(m._forward_hooks) + len(m._forward_pre_hooks) for m in model.modules())


def capture_layer_input(layer: nn.Module, run) -> tuple[torch.Tensor, dict]:
    """Run ``run()`` and return what ``layer`` received (hidden states, keyword arguments)."""
    seen = {}

    def hook(module, args, kwargs):
        seen["hidden"] = (args[0] if args else kwargs["hidden_states"]).detach().clone()
        seen["args"], seen["kwargs"] = args[1:], kwargs

    handle = layer.register_forward_pre_hook(hook, with_kwargs=True)
    try:
        run()
    finally:
        handle.remove()
    return seen["hidden"], seen


def random_weights(batch: int, views: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return affinity_weights(torch.randn(batch, views, N_PATCHES, 12, generator=g))


# affinity_weights and ivra_mix against the references.


@pytest.mark.parametrize("clip_negative", [True, False])
@pytest.mark.parametrize("shape", [(3, N_PATCHES, 5), (2, 2, N_PATCHES, 5)])
def test_affinity_weights_match_dense_reference(clip_negative, shape):
    features = np.random.default_rng(1).normal(size=shape).astype(np.float32)
    got = affinity_weights(torch.from_numpy(features), clip_negative=clip_negative)
    assert got.dtype == torch.float32 and got.shape == (*shape[:-1], shape[-2])
    np.testing.assert_allclose(got.numpy(), reference_weights(features, clip_negative), rtol=1e-4, atol=1e-5)


def test_affinity_weights_compute_in_float32_from_bf16_features():
    features = torch.randn(2, N_PATCHES, 16).to(torch.bfloat16)
    got = affinity_weights(features)
    assert got.dtype == torch.float32
    np.testing.assert_allclose(got.numpy(), reference_weights(features.float().numpy(), True), atol=1e-5)


def test_unclipped_weights_keep_negative_affinities_like_the_released_code():
    features = torch.tensor([[[1.0, 0.0], [-1.0, 0.1], [0.0, 1.0]]])
    assert (affinity_weights(features, clip_negative=False) < 0).any()
    assert (affinity_weights(features, clip_negative=True) >= 0).all()


def test_zero_feature_keeps_its_token():
    features = torch.randn(1, 4, 6)
    features[0, 2] = 0.0
    weights = affinity_weights(features)
    assert torch.equal(weights[0, 2], torch.tensor([0.0, 0.0, 1.0, 0.0]))
    tokens = torch.randn(1, 4, 3)
    assert torch.allclose(ivra_mix(tokens, weights, 0.3)[0, 2], tokens[0, 2])


@pytest.mark.parametrize("lam", [0.0, 0.3, 1.0])
@pytest.mark.parametrize("views", [None, 2])
def test_ivra_mix_matches_dense_reference(lam, views):
    rng = np.random.default_rng(2)
    lead = (3,) if views is None else (3, views)
    tokens = rng.normal(size=(*lead, N_PATCHES, 7)).astype(np.float32)
    weights = reference_weights(rng.normal(size=(*lead, N_PATCHES, 5)), True).astype(np.float32)
    got = ivra_mix(torch.from_numpy(tokens), torch.from_numpy(weights), lam)
    np.testing.assert_allclose(got.numpy(), reference_mix(tokens, weights, lam), rtol=1e-5, atol=1e-5)


def test_ivra_mix_returns_the_token_dtype():
    tokens = torch.randn(2, N_PATCHES, 16).to(torch.bfloat16)
    weights = affinity_weights(torch.randn(2, N_PATCHES, 4))
    got = ivra_mix(tokens, weights, 0.3)
    assert got.dtype == torch.bfloat16
    expected = reference_mix(tokens.float().numpy(), weights.numpy(), 0.3)
    np.testing.assert_allclose(got.float().numpy(), expected, rtol=1e-2, atol=1e-2)
    assert torch.equal(ivra_mix(tokens, weights, 0.0), tokens)


def test_shapes_and_lambda_are_checked():
    with pytest.raises(ValueError, match="features"):
        affinity_weights(torch.randn(4, 5))
    with pytest.raises(ValueError, match="weights must have shape"):
        ivra_mix(torch.randn(2, 4, 3), torch.rand(2, 5, 5), 0.3)
    with pytest.raises(ValueError, match="lambda"):
        ivra_mix(torch.randn(2, 4, 3), torch.rand(2, 4, 4), 1.5)


# Properties.

finite = st.floats(-10, 10, width=32, allow_nan=False, allow_infinity=False)
shapes = st.tuples(st.integers(1, 3), st.integers(1, 9), st.integers(1, 6))
lams = st.floats(0.0, 1.0)


@st.composite
def features_and_tokens(draw, elements=finite):
    b, n, d = draw(shapes)
    features = draw(hnp.arrays(np.float32, (b, n, d), elements=elements))
    tokens = draw(hnp.arrays(np.float32, (b, n, draw(st.integers(1, 5))), elements=finite))
    return torch.from_numpy(features), torch.from_numpy(tokens)


@settings(max_examples=60, deadline=None)
@given(features_and_tokens())
def test_clipped_rows_sum_to_one(data):
    weights = affinity_weights(data[0], clip_negative=True)
    assert (weights >= 0).all()
    torch.testing.assert_close(weights.sum(-1), torch.ones(weights.shape[:-1]), atol=1e-5, rtol=0)


@settings(max_examples=60, deadline=None)
@given(features_and_tokens(elements=st.floats(0.125, 10, width=32)))
def test_unclipped_rows_sum_to_one_where_affinities_are_positive(data):
    weights = affinity_weights(data[0], clip_negative=False)
    torch.testing.assert_close(weights.sum(-1), torch.ones(weights.shape[:-1]), atol=1e-5, rtol=0)


@settings(max_examples=60, deadline=None)
@given(features_and_tokens(), st.booleans())
def test_lambda_zero_is_the_identity(data, clip_negative):
    features, tokens = data
    assert torch.equal(ivra_mix(tokens, affinity_weights(features, clip_negative), 0.0), tokens)


@settings(max_examples=60, deadline=None)
@given(features_and_tokens(), lams)
def test_clipped_mix_stays_in_the_convex_hull_of_the_visual_tokens(data, lam):
    features, tokens = data
    mixed = ivra_mix(tokens, affinity_weights(features, clip_negative=True), lam)
    low, high = tokens.amin(dim=1, keepdim=True), tokens.amax(dim=1, keepdim=True)
    tol = 1e-5 * (1 + tokens.abs().amax())
    assert (mixed >= low - tol).all() and (mixed <= high + tol).all()


@settings(max_examples=60, deadline=None)
@given(features_and_tokens(), lams, st.booleans(), st.randoms(use_true_random=False))
def test_permuting_patches_permutes_the_output(data, lam, clip_negative, rnd):
    features, tokens = data
    order = list(range(features.shape[1]))
    rnd.shuffle(order)
    perm = torch.tensor(order)
    mixed = ivra_mix(tokens, affinity_weights(features, clip_negative), lam)
    permuted = ivra_mix(tokens[:, perm], affinity_weights(features[:, perm], clip_negative), lam)
    torch.testing.assert_close(permuted, mixed[:, perm], atol=1e-4, rtol=1e-4)


# A tiny Llama: visual tokens right after BOS, as in OpenVLA.

VOCAB = 128
PROMPT = 1 + N_PATCHES + 6
LLAMA_STARTS = torch.tensor([[1], [1]])


@pytest.fixture(scope="module")
def llama():
    torch.manual_seed(0)
    config = LlamaConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=3, num_attention_heads=4,
                         num_key_value_heads=4, vocab_size=VOCAB, pad_token_id=0, bos_token_id=1, eos_token_id=2)
    config._attn_implementation = "eager"
    return LlamaForCausalLM(config).eval()


@pytest.fixture(scope="module")
def prompt():
    ids = torch.randint(3, VOCAB, (2, PROMPT), generator=torch.Generator().manual_seed(3))
    ids[:, 0] = 1
    return ids


def llama_injector(model, **settings) -> IVRAInjector:
    return IVRAInjector(model.model.layers, IVRAConfig(**{"enabled": True, "layers": (1,), **settings}))


@torch.no_grad()
def test_disabled_and_lambda_zero_are_bit_identical(llama, prompt):
    base = llama(prompt).logits
    weights = random_weights(2, 1)
    for config in (IVRAConfig(enabled=False, layers=(1,)), IVRAConfig(enabled=True, layers=(1,), lam=0.0)):
        injector = IVRAInjector(llama.model.layers, config)
        assert (all_hooks(llama) > 0) == config.enabled
        with injector.visual_tokens(LLAMA_STARTS, weights):
            assert torch.equal(llama(prompt).logits, base)
        injector.remove()


@torch.no_grad()
def test_only_visual_positions_change_at_the_hooked_layer_input(llama, prompt):
    layer = llama.model.layers[1]
    weights = random_weights(2, 1)
    before, _ = capture_layer_input(layer, lambda: llama(prompt))
    injector = llama_injector(llama, lam=0.3)
    with injector.visual_tokens(LLAMA_STARTS, weights):
        after, _ = capture_layer_input(layer, lambda: llama(prompt))
    injector.remove()
    span = slice(1, 1 + N_PATCHES)
    outside = torch.ones(PROMPT, dtype=torch.bool)
    outside[span] = False
    assert torch.equal(after[:, outside], before[:, outside])
    assert not torch.allclose(after[:, span], before[:, span])
    torch.testing.assert_close(after[:, span], ivra_mix(before[:, span], weights[:, 0], 0.3))


@torch.no_grad()
def test_outside_the_context_the_hooks_do_nothing(llama, prompt):
    base = llama(prompt).logits
    injector = llama_injector(llama, lam=0.5, position="P3")
    assert torch.equal(llama(prompt).logits, base)
    injector.remove()


@torch.no_grad()
def test_greedy_generation_applies_ivra_once_in_the_prefill(llama, prompt, monkeypatch):
    calls = []
    monkeypatch.setattr(ivra, "ivra_mix", lambda *a: calls.append(a[0].shape) or ivra_mix(*a))
    passes = []
    counter = llama.model.layers[1].register_forward_pre_hook(lambda m, a: passes.append(a[0].shape[1]))
    weights = random_weights(2, 1)
    injector = llama_injector(llama, lam=0.5)
    with injector.visual_tokens(LLAMA_STARTS, weights):
        out = llama.generate(prompt, attention_mask=torch.ones_like(prompt), max_new_tokens=3, do_sample=False,
                             use_cache=True, return_dict_in_generate=True, output_logits=True)
    counter.remove()
    assert passes == [PROMPT, 1, 1]
    assert calls == [(2, 1, N_PATCHES, 32)]
    # Each cached step must agree with a full IVRA forward over the same prefix.
    with injector.visual_tokens(LLAMA_STARTS, weights):
        for step, logits in enumerate(out.logits):
            full = llama(out.sequences[:, : PROMPT + step]).logits[:, -1]
            torch.testing.assert_close(logits, full, atol=1e-5, rtol=1e-5)
    injector.remove()


@pytest.mark.parametrize("position", POSITIONS)
@torch.no_grad()
def test_left_padded_batch_matches_each_sample_alone(llama, position):
    g = torch.Generator().manual_seed(4)
    lengths = [PROMPT, PROMPT + 3, PROMPT + 5]
    width = max(lengths)
    samples = [torch.cat([torch.tensor([1]), torch.randint(3, VOCAB, (n - 1,), generator=g)]) for n in lengths]
    weights = random_weights(3, 1, seed=5)
    injector = llama_injector(llama, lam=0.4, position=position)

    ids = torch.zeros(3, width, dtype=torch.long)
    mask = torch.zeros(3, width, dtype=torch.long)
    for b, sample in enumerate(samples):
        ids[b, width - len(sample):] = sample
        mask[b, width - len(sample):] = 1
    position_ids = (mask.cumsum(-1) - 1).clamp_min(0)
    starts = torch.tensor([[width - n + 1] for n in lengths])
    with injector.visual_tokens(starts, weights):
        batched = llama(ids, attention_mask=mask, position_ids=position_ids).logits
    for b, sample in enumerate(samples):
        with injector.visual_tokens(torch.tensor([[1]]), weights[b : b + 1]):
            alone = llama(sample[None]).logits[0]
        torch.testing.assert_close(batched[b, width - len(sample):], alone, atol=1e-5, rtol=1e-5)
    injector.remove()


def llama_layer_by_hand(layer, x, kwargs, position, mix):
    """A Llama decoder layer written out, with ``mix`` inserted at ``position``."""
    attend = lambda h: layer.self_attn(hidden_states=h, position_embeddings=kwargs["position_embeddings"],
                                       attention_mask=kwargs["attention_mask"])[0]
    if position == "P0":
        x = mix(x)
    normed = layer.input_layernorm(x)
    attention = attend(mix(normed) if position == "P1" else normed)
    h = x + (mix(attention) if position == "P2" else attention)
    if position == "P3":
        h = mix(h)
    mlp_input = layer.post_attention_layernorm(h)
    out = h + layer.mlp(mix(mlp_input) if position == "P4" else mlp_input)
    return mix(out) if position == "output" else out


@pytest.mark.parametrize("position", POSITIONS)
@torch.no_grad()
def test_each_llama_position_mixes_exactly_where_it_should(llama, prompt, position):
    layer = llama.model.layers[1]
    x, seen = capture_layer_input(layer, lambda: llama(prompt, use_cache=False))
    weights = random_weights(2, 1)
    lam = 0.6
    plain = layer(x, *seen["args"], **seen["kwargs"])
    injector = llama_injector(llama, lam=lam, position=position)
    with injector.visual_tokens(LLAMA_STARTS, weights):
        hooked = layer(x, *seen["args"], **seen["kwargs"])
    injector.remove()
    mix = lambda h: mix_spans_by_hand(h, LLAMA_STARTS, weights, lam)
    torch.testing.assert_close(hooked, llama_layer_by_hand(layer, x, seen["kwargs"], position, mix),
                               atol=1e-6, rtol=1e-5)
    # Causal attention: BOS, before the span, never sees the mix; the span itself always does;
    # the text after it sees the mix only through this layer's attention (P0, P1).
    assert torch.equal(hooked[:, 0], plain[:, 0])
    assert not torch.allclose(hooked[:, 1 : 1 + N_PATCHES], plain[:, 1 : 1 + N_PATCHES])
    text = hooked[:, 1 + N_PATCHES :], plain[:, 1 + N_PATCHES :]
    assert torch.equal(*text) == (position not in ("P0", "P1"))


@torch.no_grad()
def test_consecutive_layers_mix_at_each_layer(llama, prompt):
    weights = random_weights(2, 1)
    last = llama.model.layers[2]
    one = llama_injector(llama, layers=(1,))
    with one.visual_tokens(LLAMA_STARTS, weights):
        after_one, _ = capture_layer_input(last, lambda: llama(prompt))
    one.remove()
    two = llama_injector(llama, layers=(1, 2))
    assert two.layer_indices == (1, 2)
    with two.visual_tokens(LLAMA_STARTS, weights):
        after_two, _ = capture_layer_input(last, lambda: llama(prompt))
    two.remove()
    torch.testing.assert_close(after_two, mix_spans_by_hand(after_one, LLAMA_STARTS, weights, 0.3))


def test_layer_indices_count_from_the_end_and_are_checked(llama):
    injector = llama_injector(llama, layers=(-2, -1))
    assert injector.layer_indices == (1, 2)
    injector.remove()
    with pytest.raises(ValueError, match="layer 3 is out of range for a model with 3 layers"):
        llama_injector(llama, layers=(3,))
    with pytest.raises(ValueError, match="not distinct consecutive"):
        llama_injector(llama, layers=(-1, 0))
    assert all_hooks(llama) == 0


@torch.no_grad()
def test_remove_leaves_no_hooks_and_the_model_as_before(llama, prompt):
    base = llama(prompt).logits
    for position in POSITIONS:
        injector = llama_injector(llama, layers=(0, 1), position=position)
        assert all_hooks(llama) > 0
        injector.remove()
        assert all_hooks(llama) == 0
    assert torch.equal(llama(prompt).logits, base)
    with pytest.raises(RuntimeError, match="removed"):
        with injector.visual_tokens(LLAMA_STARTS, random_weights(2, 1)):
            pass


@torch.no_grad()
def test_misuse_is_reported(llama, prompt):
    injector = llama_injector(llama)
    weights = random_weights(2, 1)
    with injector.visual_tokens(LLAMA_STARTS, weights):
        with pytest.raises(RuntimeError, match="nested"):
            with injector.visual_tokens(LLAMA_STARTS, weights):
                pass
        with pytest.raises(RuntimeError, match="2 samples but the model runs 1"):
            llama(prompt[:1])
    with pytest.raises(ValueError, match="must not overlap"):
        with injector.visual_tokens(torch.tensor([[1, 4]]), random_weights(1, 2)):
            pass
    with pytest.raises(ValueError, match="integer"):
        with injector.visual_tokens(LLAMA_STARTS.float(), weights):
            pass
    injector.remove()


# A tiny BART encoder: FLOWER's layout, [pooled | patches] per view, then <Flow> and text.

BART_LEN = 2 * (1 + N_PATCHES) + 5
BART_STARTS = torch.tensor([[1, 2 + N_PATCHES], [1, 2 + N_PATCHES]])


@pytest.fixture(scope="module")
def bart():
    torch.manual_seed(0)
    config = BartConfig(d_model=32, encoder_layers=3, decoder_layers=1, encoder_attention_heads=4,
                        decoder_attention_heads=4, encoder_ffn_dim=64, decoder_ffn_dim=64, vocab_size=VOCAB,
                        max_position_embeddings=64)
    return BartModel(config).encoder.eval()


@pytest.fixture(scope="module")
def embeds():
    return torch.randn(2, BART_LEN, 32, generator=torch.Generator().manual_seed(6))


def bart_injector(encoder, **settings) -> IVRAInjector:
    return IVRAInjector(encoder.layers, IVRAConfig(**{"enabled": True, "layers": (1,), **settings}))


@torch.no_grad()
def test_bart_disabled_and_lambda_zero_are_bit_identical(bart, embeds):
    base = bart(inputs_embeds=embeds).last_hidden_state
    for config in (IVRAConfig(enabled=False, layers=(-1,)), IVRAConfig(enabled=True, layers=(1,), lam=0.0)):
        injector = IVRAInjector(bart.layers, config)
        with injector.visual_tokens(BART_STARTS, random_weights(2, 2)):
            assert torch.equal(bart(inputs_embeds=embeds).last_hidden_state, base)
        injector.remove()


@torch.no_grad()
def test_bart_views_are_mixed_separately_and_nothing_else_changes(bart, embeds):
    layer = bart.layers[1]
    weights = random_weights(2, 2)
    before, _ = capture_layer_input(layer, lambda: bart(inputs_embeds=embeds))
    injector = bart_injector(bart, lam=0.5)
    with injector.visual_tokens(BART_STARTS, weights):
        after, _ = capture_layer_input(layer, lambda: bart(inputs_embeds=embeds))
    injector.remove()
    views = [slice(1, 1 + N_PATCHES), slice(2 + N_PATCHES, 2 + 2 * N_PATCHES)]
    untouched = [0, 1 + N_PATCHES, *range(2 + 2 * N_PATCHES, BART_LEN)]  # pooled tokens, <Flow>, text
    assert torch.equal(after[:, untouched], before[:, untouched])
    for v, span in enumerate(views):
        torch.testing.assert_close(after[:, span], ivra_mix(before[:, span], weights[:, v], 0.5))


def bart_layer_by_hand(layer, x, args, position, mix):
    """A BART encoder layer (post-LN) written out, with ``mix`` inserted at ``position``."""
    if position == "P0":
        x = mix(x)
    attention = layer.self_attn(mix(x) if position == "P1" else x, attention_mask=args[0])[0]
    h = layer.self_attn_layer_norm(x + (mix(attention) if position == "P2" else attention))
    if position == "P3":
        h = mix(h)
    mlp = layer.fc2(layer.activation_fn(layer.fc1(mix(h) if position == "P4" else h)))
    out = layer.final_layer_norm(h + mlp)
    return mix(out) if position == "output" else out


@pytest.mark.parametrize("position", POSITIONS)
@torch.no_grad()
def test_each_bart_position_mixes_exactly_where_it_should(bart, embeds, position):
    layer = bart.layers[1]
    x, seen = capture_layer_input(layer, lambda: bart(inputs_embeds=embeds))
    weights = random_weights(2, 2)
    plain = layer(x, *seen["args"], **seen["kwargs"])
    injector = bart_injector(bart, lam=0.6, position=position)
    with injector.visual_tokens(BART_STARTS, weights):
        hooked = layer(x, *seen["args"], **seen["kwargs"])
    injector.remove()
    mix = lambda h: mix_spans_by_hand(h, BART_STARTS, weights, 0.6)
    torch.testing.assert_close(hooked, bart_layer_by_hand(layer, x, seen["args"], position, mix), atol=1e-6, rtol=1e-5)
    # Only this layer's attention carries the mix to other tokens (P0, P1); the pooled tokens,
    # <Flow> and the text are otherwise left exactly as they were.
    views = [*range(1, 1 + N_PATCHES), *range(2 + N_PATCHES, 2 + 2 * N_PATCHES)]
    others = [0, 1 + N_PATCHES, *range(2 + 2 * N_PATCHES, BART_LEN)]
    assert not torch.allclose(hooked[:, views], plain[:, views])
    assert torch.equal(hooked[:, others], plain[:, others]) == (position not in ("P0", "P1"))


def test_p1_and_p4_differ_from_p0_and_p3_in_bart(bart, embeds):
    """Same value, different effect: P1/P4 leave the residual unmixed."""
    layer, weights = bart.layers[1], random_weights(2, 2)
    x, seen = capture_layer_input(layer, lambda: bart(inputs_embeds=embeds))
    outputs = {}
    for position in ("P0", "P1", "P3", "P4"):
        injector = bart_injector(bart, position=position)
        with torch.no_grad(), injector.visual_tokens(BART_STARTS, weights):
            outputs[position] = layer(x, *seen["args"], **seen["kwargs"])
        injector.remove()
    assert not torch.allclose(outputs["P0"], outputs["P1"])
    assert not torch.allclose(outputs["P3"], outputs["P4"])


# Generic blocks.


class Block(nn.Module):
    def __init__(self, width: int):
        super().__init__()
        self.proj = nn.Linear(width, width)

    def forward(self, x):
        return x + torch.tanh(self.proj(x))


@torch.no_grad()
def test_generic_blocks_support_block_input_and_output_only():
    torch.manual_seed(0)
    blocks = nn.ModuleList([Block(16) for _ in range(2)])
    x = torch.randn(2, 3 + N_PATCHES, 16)
    starts, weights = torch.tensor([[2], [3]]), random_weights(2, 1)
    mix = lambda h: mix_spans_by_hand(h, starts, weights, 0.3)
    expected = {"P0": blocks[1](blocks[0](mix(x))), "output": mix(blocks[1](blocks[0](x)))}
    for position, layer in (("P0", 0), ("output", 1)):
        injector = IVRAInjector(blocks, IVRAConfig(enabled=True, layers=(layer,), position=position))
        with injector.visual_tokens(starts, weights):
            torch.testing.assert_close(blocks[1](blocks[0](x)), expected[position])
        injector.remove()
    for position in ("P1", "P2", "P3", "P4"):
        with pytest.raises(ValueError, match=f"{position} needs .* Block supports only P0 and output"):
            IVRAInjector(blocks, IVRAConfig(enabled=True, layers=(0,), position=position))
    assert all_hooks(blocks) == 0
