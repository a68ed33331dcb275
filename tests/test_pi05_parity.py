"""Golden parity with pi05_tiny: LeRobot v0.4.4 π0.5 run by the official code, float32 on CPU.

tests/fixtures/pi05_tiny/README.md (copied from the shared fixture) says what ran. The model runs
here from the reference's own model-input images of sample 0 (``s0_img_pre``) and its token ids
(the fixture's tokenizer is a word-level stand-in; its vocabulary is rebuilt below from the
fixture's prompt/ids pairs). ``libero_ivra_shape.json`` is the tiny shape (fixture_meta.json
``effective``), the one file added to the checkpoint.

Tolerances (README "Float32 rounding of the reference itself"): each is 10x the reference's own
max |fp64 - fp32| over its three samples, rounded up, as the fixture recommends; measured here
(2-core AMD EPYC, default and avx2 kernels) our error sits at 0.05-0.3x of each spread. The
smallest wrong variant (causal attention in the chunk, 0.020) is 1000x the chunk tolerance.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from tokenizers import Regex, Tokenizer, models, pre_tokenizers

from libero_ivra.errors import UserError
from libero_ivra.policies.pi05 import modeling
from libero_ivra.policies.pi05.config import read_config
from libero_ivra.policies.pi05.loading import build_on_meta, count_parameters, load_model
from libero_ivra.policies.pi05.prompt import build_prompt, state_bins
from libero_ivra.policies.pi05.tokenizer import PromptTokenizer

FIXTURE = Path(__file__).parent / "fixtures" / "pi05_tiny"
META = json.loads((FIXTURE / "fixture_meta.json").read_text())
pytestmark = pytest.mark.usefixtures("torch_one_thread")  # as the fixture ran; faster on a shared machine

# 10 x max|fp64-fp32| of the reference (fixture_meta.json fp64_vs_fp32), rounded up.
TOL_SIGLIP = 2e-4         # spread 1.6e-5
TOL_EMBS = 3e-4           # spread 2.2e-5 (valid rows)
TOL_HIDDEN = 4e-4         # spread 2.5e-5 / 3.2e-5 (layers 0 / 1, valid rows)
TOL_FINAL_NORM = 3e-4     # spread 2.3e-5
TOL_TIME_COND = 7e-5      # spread 6.6e-6
TOL_V0 = 9e-6             # spread 8.6e-7 (step 0)
TOL_V = 2e-4              # spread 1.3e-5 (all steps)
TOL_CHUNK = 2e-5          # spread 1.7e-6
VARIANT_FACTOR = 100      # a wrong variant must move the chunk by >= 100x TOL_CHUNK


@pytest.fixture(scope="module")
def data():
    return dict(np.load(FIXTURE / "inputs.npz")), dict(np.load(FIXTURE / "expected.npz"))


@pytest.fixture(scope="module")
def core():
    return load_model(FIXTURE).model


def model_inputs(data, sample: int = 0, prompt_ids=None):
    inputs, expected = data
    images = torch.from_numpy(expected["s0_img_pre"])
    slots = torch.cat([images, -torch.ones(1, *images.shape[1:])])[None]  # empty camera: -1, after the present
    masks = torch.from_numpy(expected["s0_img_mask"])[None]
    ids, mask = prompt_ids if prompt_ids is not None else (inputs["s0_tokens"], inputs["s0_token_mask"])
    return slots, masks, torch.from_numpy(np.asarray(ids))[None], torch.from_numpy(np.asarray(mask))[None]


@pytest.fixture(scope="module")
def reference_run(core, data):
    trace = {}
    with torch.inference_mode():
        chunk = core.sample_actions(*model_inputs(data), torch.from_numpy(data[0]["s0_noise"])[None], trace=trace)
    return chunk, trace


def max_err(ours: torch.Tensor, want: np.ndarray, rows=None) -> float:
    ours = ours.detach().float().numpy()
    assert ours.shape == want.shape, (ours.shape, want.shape)
    if rows is not None:
        ours, want = ours[..., rows, :], want[..., rows, :]
    return float(np.abs(ours - want).max())


# -- model ---------------------------------------------------------------------------------------------

def test_parameter_counts_on_meta(tmp_path):
    tiny = build_on_meta(read_config(FIXTURE))
    assert count_parameters(tiny) == META["effective"]["n_params"] == 849_696
    # The fixture's config.json without the tiny shape file: LeRobot's variant sizes (gemma_2b, gemma_300m).
    (tmp_path / "config.json").write_text((FIXTURE / "config.json").read_text())
    real = build_on_meta(read_config(tmp_path))
    assert count_parameters(real) == META["default_pi05_param_count"]["total_unique"] == 3_616_757_520


def test_strict_loading_names_the_first_bad_key(tmp_path):
    from safetensors.torch import load_file, save_file

    tensors = load_file(FIXTURE / "model.safetensors")
    for name in ("config.json", "libero_ivra_shape.json"):
        (tmp_path / name).write_text((FIXTURE / name).read_text())
    dropped = dict(tensors)
    dropped.pop("model.time_mlp_in.bias")
    save_file(dropped, tmp_path / "model.safetensors")
    with pytest.raises(UserError, match=r"lacks 1 weight\(s\) the model needs: model\.time_mlp_in\.bias$"):
        load_model(tmp_path)
    extra = dict(tensors, **{"model.extra.weight": torch.zeros(2)})
    save_file(extra, tmp_path / "model.safetensors")
    with pytest.raises(UserError, match=r"holds 1 weight\(s\) this model does not have: model\.extra\.weight "):
        load_model(tmp_path)


def test_tied_embedding_is_the_lm_head(core):
    pg = core.paligemma_with_expert.paligemma
    assert pg.model.language_model.embed_tokens.weight is pg.lm_head.weight


def test_siglip_and_prefix_embeddings(reference_run, data):
    _, trace = reference_run
    expected = data[1]
    assert max_err(trace["siglip"][0], expected["s0_siglip"]) <= TOL_SIGLIP
    pad = expected["s0_prefix_pad_mask"]
    assert np.array_equal(trace["prefix_pad_mask"][0].numpy(), pad)
    assert not expected["s0_prefix_att_mask"].any()  # bidirectional prefix: every att mask 0
    assert max_err(trace["prefix_embs"][0], expected["s0_prefix_embs"], pad) <= TOL_EMBS


def test_prefix_layers_and_final_norm(reference_run, data):
    _, trace = reference_run
    expected = data[1]
    pad = expected["s0_prefix_pad_mask"]
    for layer in range(2):
        assert max_err(trace["prefix_hidden"][layer][0], expected["s0_prefix_hidden"][layer], pad) <= TOL_HIDDEN
    assert max_err(trace["prefix_hidden"][2][0], expected["s0_prefix_final_norm"], pad) <= TOL_FINAL_NORM


def test_time_condition_velocities_and_chunk(reference_run, data):
    chunk, trace = reference_run
    expected = data[1]
    assert max_err(torch.cat(trace["time_cond"]), expected["s0_time_cond"]) <= TOL_TIME_COND
    assert max_err(trace["v"][0][0], expected["s0_v"][0]) <= TOL_V0
    assert max_err(torch.stack([v[0] for v in trace["v"]]), expected["s0_v"]) <= TOL_V
    assert max_err(chunk[0], expected["s0_chunk_norm_padded"]) <= TOL_CHUNK
    assert max_err(chunk[0, :, :7], expected["s0_chunk_norm"]) <= TOL_CHUNK


def test_time_grid_is_float32_of_the_python_values():
    grid = [float(np.float32(1.0 + k * (-1.0 / 10))) for k in range(10)]
    assert grid == META["effective"]["time_grid_float32_fed_to_model"]


# -- prompt, bins, ids ----------------------------------------------------------------------------------

def stand_in_tokenizer(data) -> Tokenizer:
    """The fixture's word-level stand-in, rebuilt from its prompt/ids pairs (README "Stand-ins"): words,
    single digits, single whitespace and punctuation; <pad>=0 <eos>=1 <bos>=2 <unk>=3. The digit ids run
    20..29 in order; '3' (23) occurs in none of the three prompts and is filled in from that run."""
    inputs = data[0]
    pattern = r"[A-Za-z]+|\d|\s|[^\w\s]"
    vocab = {"<pad>": 0, "<eos>": 1, "<bos>": 2, "<unk>": 3, "3": 23}
    import re

    for s in range(3):
        ids = inputs[f"s{s}_tokens"][inputs[f"s{s}_token_mask"]]
        for piece, token in zip(re.findall(pattern, str(inputs[f"s{s}_prompt"])), ids[1:], strict=True):
            assert vocab.setdefault(piece, int(token)) == token
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Split(Regex(pattern), behavior="isolated")
    return tok


@pytest.mark.parametrize("sample", [0, 1, 2])
def test_bins_prompt_and_ids_exact(data, sample):
    inputs, expected = data
    bins = state_bins(expected[f"s{sample}_state_norm"])
    assert np.array_equal(bins, expected[f"s{sample}_state_disc"])
    prompt = build_prompt(str(inputs[f"s{sample}_task"]), bins)
    assert prompt == str(expected[f"s{sample}_prompt"]) == str(inputs[f"s{sample}_prompt"])
    ids, mask = PromptTokenizer(stand_in_tokenizer(data))([prompt])
    assert np.array_equal(ids[0], expected[f"s{sample}_tokens"]) and np.array_equal(mask[0], expected[f"s{sample}_token_mask"])
    assert ids[0, 0] == 2 and ids[0, mask[0].sum():].tolist() == [0] * (200 - mask[0].sum())


def test_bins_unclipped_and_edges_upward():
    z = np.array([-1.7, -1.0, 0.5, 0.9921875, 2.5, 0.0], dtype=np.float32)
    assert state_bins(z)[:6].tolist() == [-1, 0, 192, 255, 255, 128]
    assert state_bins(z)[6:].tolist() == [128] * 26  # zero pads to 32 dimensions


def test_prompt_cleans_the_task():
    assert build_prompt("  put_the bowl\non it \n", [1, -1]) == "Task: put the bowl on it, State: 1 -1;\nAction: "


# -- wrong variants (README table; sample 0, max |Δ| of the normalised chunk) ---------------------------

_PREFIX_CACHE: dict = {}


def run_variant(core, data, *, images_scale=1.0, text_scale=1.0, masks=None, blind=False, time_fn=None,
                steps=10, prompt_ids=None):
    """The reference flow with one deviation, built from the model's own stages. Variants that leave
    the prefix as it is share one prefix pass (it is deterministic)."""
    slots, image_masks, ids, mask = model_inputs(data, prompt_ids=prompt_ids)
    if masks is not None:
        image_masks = masks
    same_prefix = images_scale == 1.0 and text_scale == 1.0 and masks is None and prompt_ids is None
    with torch.inference_mode():
        if same_prefix and id(core) in _PREFIX_CACHE:
            cache = _PREFIX_CACHE[id(core)]
        else:
            embs, pad, _ = core.embed_prefix(slots, image_masks, ids, mask)
            n_img = slots.shape[1] * 256
            embs = torch.cat([embs[:, :n_img] * images_scale, embs[:, n_img:] * text_scale], dim=1)
            cache = core.prefix_pass(embs, pad)
            if same_prefix:
                _PREFIX_CACHE[id(core)] = cache
        if blind:
            cache = cache.blind()
        x = torch.from_numpy(data[0]["s0_noise"])[None]
        dt = -1.0 / steps
        for k in range(steps):
            t = torch.full((1,), 1.0 + k * dt, dtype=torch.float32)
            x = x + dt * core.velocity(x, time_fn(t) if time_fn else t, cache)
    return x[0, :, :7]


def chunk_shift(chunk: torch.Tensor, data) -> float:
    return float(np.abs(chunk.numpy() - data[1]["s0_chunk_norm"]).max())


def test_the_variant_runner_reproduces_the_reference(core, data):
    assert chunk_shift(run_variant(core, data), data) <= TOL_CHUNK


def test_rejects_causal_attention_inside_the_chunk(core, data, monkeypatch):
    original = modeling.make_att_2d_masks

    def causal_suffix(pad, att):
        return original(pad, torch.ones_like(att) if att[:, 0].all() and att.shape[1] == 50 else att)

    monkeypatch.setattr(modeling, "make_att_2d_masks", causal_suffix)
    shift = chunk_shift(run_variant(core, data), data)
    assert shift >= VARIANT_FACTOR * TOL_CHUNK and math.isclose(shift, 0.0200, abs_tol=5e-4)


def test_rejects_action_tokens_blind_to_the_prefix(core, data):
    assert chunk_shift(run_variant(core, data, blind=True), data) >= VARIANT_FACTOR * TOL_CHUNK


def test_rejects_time_fed_as_one_minus_t(core, data):
    assert chunk_shift(run_variant(core, data, time_fn=lambda t: 1 - t), data) >= VARIANT_FACTOR * TOL_CHUNK


def test_rejects_one_flow_step_fewer(core, data):
    assert chunk_shift(run_variant(core, data, steps=9), data) >= VARIANT_FACTOR * TOL_CHUNK


def test_rejects_empty_camera_as_valid(core, data):
    masks = torch.ones(1, 3, dtype=torch.bool)
    assert chunk_shift(run_variant(core, data, masks=masks), data) >= VARIANT_FACTOR * TOL_CHUNK


def test_rejects_image_features_divided_by_sqrt_width(core, data):
    assert chunk_shift(run_variant(core, data, images_scale=1 / math.sqrt(48)), data) >= VARIANT_FACTOR * TOL_CHUNK


def test_rejects_language_embeddings_not_scaled(core, data):
    assert chunk_shift(run_variant(core, data, text_scale=1 / math.sqrt(48)), data) >= VARIANT_FACTOR * TOL_CHUNK


@pytest.mark.parametrize("bins_of", [lambda z: state_bins(z) + 1,  # the `+1` bins (no `- 1`)
                                     lambda z: np.searchsorted(np.linspace(-1, 1, 257)[:-1], np.pad(z, (0, 24)),
                                                               side="left") - 1])  # bucketize-style edges
def test_rejects_wrong_bins(core, data, bins_of):
    inputs, expected = data
    z = expected["s0_state_norm"]
    bins = bins_of(z)
    assert not np.array_equal(bins, expected["s0_state_disc"])
    ids = PromptTokenizer(stand_in_tokenizer(data))([build_prompt(str(inputs["s0_task"]), bins)])
    chunk = run_variant(core, data, prompt_ids=(ids[0][0], ids[1][0]))
    assert chunk_shift(chunk, data) >= VARIANT_FACTOR * TOL_CHUNK


# -- the whole eval path, raw observation to env actions (all three samples) ---------------------------

TOL_STATE_ENV = 2e-6      # spread 1.6e-7
TOL_STATE_NORM = 5e-6     # spread 5.0e-7
TOL_IMG = 8e-5            # spread 7.7e-6
TOL_ACTIONS = 2e-5        # spread 1.6e-6 (chunk_unnorm, env_actions)


@pytest.fixture(scope="module")
def processor(data):
    from libero_ivra.policies.lerobot.processors import read_processors
    from libero_ivra.policies.pi05.processing import Pi05Processor

    return Pi05Processor(read_config(FIXTURE), read_processors(FIXTURE), PromptTokenizer(stand_in_tokenizer(data)))


@pytest.fixture(scope="module")
def eval_path(core, data, processor):
    from libero_ivra.policies.lerobot.observation import libero_state

    inputs = data[0]
    out = []
    for s in range(3):
        # The LeRobot protocol hands over frames already turned 180 degrees (LiberoProcessorStep's flip).
        frames = {f"observation.images.{k}": np.ascontiguousarray(inputs[f"s{s}_pixels_{k}"][None, ::-1, ::-1])
                  for k in ("image", "image2")}
        state = libero_state(inputs[f"s{s}_robot0_eef_pos"][None], inputs[f"s{s}_robot0_eef_quat"][None],
                             inputs[f"s{s}_robot0_gripper_qpos"][None])
        batch = processor.inputs(frames, state, [str(inputs[f"s{s}_task"])])
        with torch.inference_mode():
            chunk = core.sample_actions(batch.images, batch.image_masks, batch.tokens, batch.token_mask,
                                        torch.from_numpy(inputs[f"s{s}_noise"])[None])
        out.append((state, batch, chunk, processor.actions(chunk)))
    return out


@pytest.mark.parametrize("s", [0, 1, 2])
def test_eval_path_matches_the_reference(eval_path, data, s):
    expected = data[1]
    state, batch, chunk, actions = eval_path[s]
    assert max_err(state[0], expected[f"s{s}_state_env"]) <= TOL_STATE_ENV
    assert max_err(batch.state_norm[0], expected[f"s{s}_state_norm"]) <= TOL_STATE_NORM
    assert batch.prompts[0] == str(expected[f"s{s}_prompt"])
    assert np.array_equal(batch.tokens[0].numpy(), expected[f"s{s}_tokens"])
    assert np.array_equal(batch.image_masks[0].numpy(), expected[f"s{s}_img_mask"])
    images = batch.images[0].double()
    assert max_err(images[:, :, ::14, ::14], expected[f"s{s}_img_pre_sub14"]) <= TOL_IMG
    # per-slot sums over 3*224*224 values: the bound is the per-pixel one times the count
    assert max_err(images.sum(dim=(1, 2, 3))[:, None], expected[f"s{s}_img_pre_sum"][:, None]) <= TOL_IMG * 3 * 224 * 224
    if s == 0:
        assert max_err(batch.images[0, :2], expected["s0_img_pre"]) <= TOL_IMG
    assert max_err(chunk[0, :, :7], expected[f"s{s}_chunk_norm"]) <= TOL_CHUNK
    assert max_err(actions[0], expected[f"s{s}_chunk_unnorm"]) <= TOL_ACTIONS
    # n_action_steps = 10: the eval sends the chunk's first ten actions
    assert max_err(actions[0, :10], expected[f"s{s}_env_actions"]) <= TOL_ACTIONS
