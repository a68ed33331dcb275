"""X-VLA against the official LeRobot code (fixture xvla_tiny: lerobot 0.4.4, float32, CPU).

Every stage the fixture README lists, from the simulator's raw observation to the 7-D env action.
Tolerances: ``golden.FACTOR`` x the fixture's own float32 rounding of the stage (its README's max
|fp64 - fp32|, read from fixture_meta.json ``fp64_minus_fp32_max_abs``). A stage the README gives
no figure for takes the figure of the nearest stage downstream that contains it (named at each
assertion): the DaViT stages the last stage's, the transformer's projections block 0's input,
which sums them. Lookups (text embeddings, soft prompts, position tables) are exact. Env actions
are compared as rotations where an axis-angle sits near pi (the two equivalent vectors). Each of
the README's 16 wrong variants is applied here as the same one-line edit: it must reproduce the
variant's stored output, and that output must miss the expected one by >= 100x the tolerance.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from golden import FACTOR, assert_within_rounding
from libero_ivra.policies.lerobot import flip_180, image_tensor
from libero_ivra.policies.xvla import actions, modeling, processing
from libero_ivra.policies.xvla.loading import load_xvla

FIXTURE = Path(__file__).parent / "fixtures" / "xvla_tiny"
CAMERAS = {"agentview": "env_agentview_image_uint8", "robot0_eye_in_hand": "env_eye_in_hand_image_uint8"}
NEAR_PI = 1e-2  # axis-angles within this of pi are compared as rotation matrices


@pytest.fixture(scope="module")
def fixture():
    meta = json.loads((FIXTURE / "fixture_meta.json").read_text())
    return dict(np.load(FIXTURE / "inputs.npz")), dict(np.load(FIXTURE / "expected.npz")), meta["fp64_minus_fp32_max_abs"]


@pytest.fixture(scope="module")
def loaded(torch_one_thread):
    return load_xvla(FIXTURE)


def frames_of(inputs, i):
    """Sample ``i`` as the simulator layer hands it over: raw renders, eef_pos and the controller's matrix."""
    out = {cam: inputs[key][i] for cam, key in CAMERAS.items()}
    out["robot0_eef_pos"] = inputs["robot_state_eef_pos"][i]
    out["controller_ee_ori_mat"] = inputs["robot_state_eef_mat"][i]
    return out


def run(loaded, inputs, i, steps=None):
    """Sample ``i`` through the processor and the model: ``(chunk [12, 20], env actions [6, 7])``."""
    batch = loaded.processor([frames_of(inputs, i)], [str(inputs["task"][i])])
    with torch.inference_mode():
        chunk = loaded.model(batch.pixel_values, batch.image_mask, batch.input_ids, batch.proprio, batch.domain_id,
                             torch.from_numpy(inputs["noise"][i:i + 1]), steps)[0].numpy()
    return chunk, actions.env_actions(chunk[: loaded.model.config.n_action_steps])


def rotation(axis_angle):
    """Rodrigues: ``[N, 3]`` axis-angles -> ``[N, 3, 3]`` float64 rotation matrices."""
    aa = np.asarray(axis_angle, dtype=np.float64).reshape(-1, 3)
    angle = np.linalg.norm(aa, axis=-1, keepdims=True)
    k = np.where(angle > 0, aa / np.where(angle > 0, angle, 1), 0)
    kx = np.zeros((len(aa), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx = kx - kx.transpose(0, 2, 1)
    s, c = np.sin(angle)[:, :, None], np.cos(angle)[:, :, None]
    return np.eye(3) + s * kx + (1 - c) * kx @ kx


def env_action_distance(got, want) -> float:
    """Max difference of position, gripper and orientation: axis-angle where the angle is clear of pi,
    rotation matrices everywhere (so a flip between (axis, pi) and (-axis, pi) costs nothing)."""
    got, want = np.asarray(got, np.float64).reshape(-1, 7), np.asarray(want, np.float64).reshape(-1, 7)
    d = max(np.abs(got[:, :3] - want[:, :3]).max(), np.abs(got[:, 6] - want[:, 6]).max(),
            np.abs(rotation(got[:, 3:6]) - rotation(want[:, 3:6])).max())
    clear = np.abs(np.linalg.norm(want[:, 3:6], axis=-1) - np.pi) > NEAR_PI
    if clear.any():
        d = max(d, np.abs(got[clear, 3:6] - want[clear, 3:6]).max())
    return float(d)


@pytest.fixture(scope="module")
def stages(fixture, loaded):
    """Every recorded stage of the three samples, from hooks on the modules the forward runs."""
    inputs, _, _ = fixture
    model = loaded.model
    vt, proj, enc = model.vlm.vision_tower, model.vlm.multi_modal_projector, model.vlm.encoder
    out = []
    for i in range(3):
        batch = loaded.processor([frames_of(inputs, i)], [str(inputs["task"][i])])
        with torch.inference_mode():
            tokens_, _ = model.image_features(batch.pixel_values, batch.image_mask)
            text = model.vlm.embed(batch.input_ids)
            embeds = model.encoder_inputs(tokens_, batch.input_ids)
        rec: dict[str, list] = {}

        def keep(name, fn=lambda o: o):
            return lambda _m, _a, o: rec.setdefault(name, []).append(fn(o).detach().clone())

        tokens = lambda o: o.flatten(2).transpose(1, 2)  # noqa: E731  [N, C, H, W] -> [N, HW, C]
        first = lambda o: o[0] if isinstance(o, tuple) else o  # noqa: E731
        hooks = [vt.convs[0].register_forward_hook(keep("conv0", tokens)),
                 vt.convs[3].register_forward_hook(keep("conv3", tokens)),
                 *[vt.blocks[s][-1].register_forward_hook(keep(f"stage{s}", tokens)) for s in range(4)],
                 proj.image_position_embed.register_forward_hook(keep("pos")),
                 proj.visual_temporal_embed.register_forward_hook(keep("temporal")),
                 enc.embed_positions.register_forward_hook(keep("positions")),
                 enc.layernorm_embedding.register_forward_hook(keep("layernorm_embedding")),
                 *[layer.register_forward_hook(keep(f"layer{j}", first)) for j, layer in enumerate(enc.layers)],
                 model.transformer.action_encoder.register_forward_hook(keep("action_encoder")),
                 model.transformer.norm.register_forward_hook(keep("final_norm")),
                 model.transformer.blocks[0].register_forward_hook(
                     lambda _m, a, o: rec.setdefault("hidden", []).append([a[0].clone(), o.clone()])),
                 *[b.register_forward_hook(keep(f"block{j}")) for j, b in enumerate(model.transformer.blocks)],
                 model.transformer.register_forward_hook(
                     lambda _m, a, o: rec.setdefault("calls", []).append((a[0].clone(), a[2].clone(), o.clone())))]
        with pytest.MonkeyPatch.context() as mp:
            real_pre, real_time = modeling.preprocess, modeling.timestep_embedding

            def pre(proprio, x_t):
                rec.setdefault("x_t", []).append(x_t.clone())
                out_ = real_pre(proprio, x_t)
                rec.setdefault("proprio_m", []).append(out_[0].clone())
                return out_

            def time_emb(t, dim):
                emb = real_time(t, dim)
                rec.setdefault("time_emb", []).append(emb.clone())
                return emb

            mp.setattr(modeling, "preprocess", pre)
            mp.setattr(modeling, "timestep_embedding", time_emb)
            try:
                with torch.inference_mode():
                    encoded = model.encode(batch.pixel_values, batch.image_mask, batch.input_ids)
                    chunk = model.denoise(encoded, batch.proprio, batch.domain_id, torch.from_numpy(inputs["noise"][i:i + 1]))
            finally:
                for h in hooks:
                    h.remove()
        out.append(dict(rec, batch=batch, image_tokens=tokens_, text=text, embeds=embeds, encoded=encoded, chunk=chunk))
    return out


def check(actual, want, spread, key, index=None):
    assert_within_rounding(actual, want, spread[key] if index is None else spread[key][index])


@pytest.mark.parametrize("i", range(3))
def test_state_tokens_and_images(fixture, loaded, stages, i):
    inputs, expected, spread = fixture
    s = stages[i]
    state = processing.libero_state(inputs["robot_state_eef_pos"][i:i + 1], inputs["robot_state_eef_mat"][i:i + 1])
    check(state[0], expected["state_after_env_processor"][i], spread, "state_after_env_processor")
    check(s["batch"].proprio[0], expected["proprio_padded"][i], spread, "state_after_env_processor")
    check(s["proprio_m"][0][0], expected["proprio_after_space_preprocess"][i], spread, "state_after_env_processor")
    # The tokenizer step: 22 ids then pads, the pads fed to the encoder like the rest.
    np.testing.assert_array_equal(s["batch"].input_ids[0].numpy(), inputs["lang_tokens"][i])
    assert int(s["batch"].domain_id[0]) == int(inputs["domain_id"][i]) == 3  # from the policy preprocessor
    np.testing.assert_array_equal(s["batch"].image_mask[0].numpy(), expected["model_image_mask"][i])
    # /255 and the flip of the agent view alone: the same float32 values, so the row sums are exact.
    raw = [flip_180(image_tensor(inputs[CAMERAS["agentview"]][i:i + 1])),
           image_tensor(inputs[CAMERAS["robot0_eye_in_hand"]][i:i + 1])]
    for v in range(2):
        np.testing.assert_array_equal(raw[v][0].double().sum(-1).numpy(), expected["env_processed_images_row_sums"][i, v])
        img = s["batch"].pixel_values[0, v]
        for prefix in ("imagenet_images", "model_images"):
            check(img[:, ::7, ::7], expected[f"{prefix}_stride7"][i, v], spread, "imagenet_images")
            check(img[:, 96:160, 100:164], expected[f"{prefix}_crop_r96_160_c100_164"][i, v], spread, "imagenet_images")
        check(img.double().sum(-1), expected["model_images_row_sums"][i, v], {"x": 256 * spread["imagenet_images"]}, "x")


@pytest.mark.parametrize("i", range(3))
def test_davit_projection_and_image_tokens(fixture, stages, i):
    _, expected, spread = fixture
    s = stages[i]
    last = "davit_stage_last_out"  # the README's one DaViT figure: an upper bound for the stages before it
    check(s["conv0"][0][:, ::8], expected["davit_conv0_out_tokens_stride8"][i], spread, last)
    check(s["stage0"][0][:, ::8], expected["davit_stage0_out_tokens_stride8"][i], spread, last)
    check(s["stage1"][0], expected["davit_stage1_out"][i], spread, last)
    check(s["stage2"][0], expected["davit_stage2_out"][i], spread, last)
    check(s["conv3"][0], expected["davit_conv3_out"][i], spread, last)
    check(s["stage3"][0], expected["davit_stage3_out"][i], spread, last)
    np.testing.assert_array_equal(s["pos"][0][0].permute(1, 2, 0).numpy(), expected["image_pos_embed"][i])  # a lookup
    np.testing.assert_array_equal(s["temporal"][0].numpy(), expected["visual_temporal_embed"][i])  # frame 0's row
    check(s["image_tokens"][0], expected["image_features_valid_views"][i], spread, "image_features_valid_views")


@pytest.mark.parametrize("i", range(3))
def test_encoder_over_the_agent_view_and_all_64_text_tokens(fixture, stages, i):
    _, expected, spread = fixture
    s = stages[i]
    np.testing.assert_array_equal(s["text"][0].numpy(), expected["text_embeds"][i])  # the shared table, unscaled
    check(s["embeds"][0], expected["encoder_inputs_embeds"][i], spread, "encoder_inputs_embeds")
    assert expected["encoder_attention_mask"][i].all()  # the reference attends to all: here no mask at all
    np.testing.assert_array_equal(s["positions"][0].reshape(-1, 32).numpy(), expected["encoder_embed_positions"][i])
    check(s["layernorm_embedding"][0][0], expected["encoder_after_layernorm_embedding"][i], spread,
          "encoder_after_layernorm_embedding")
    for j in range(2):
        check(s[f"layer{j}"][0][0], expected["encoder_layer_outputs"][i, j], spread, f"encoder_layer{j}_out")
    check(s["encoded"].vlm_features[0], expected["vlm_features"][i], spread, "vlm_features")
    check(s["encoded"].aux_visual_inputs[0], expected["aux_visual_inputs"][i], spread, "aux_visual_inputs")


@pytest.mark.parametrize("i", range(3))
def test_transformer_every_denoising_call_and_the_chunk(fixture, loaded, stages, i):
    inputs, expected, spread = fixture
    s = stages[i]
    tf = loaded.model.transformer
    domain = s["batch"].domain_id
    with torch.inference_mode():
        soft = tf.soft_prompt_hub(domain).view(1, 8, 48)
        vlm_proj, aux_proj = tf.vlm_proj(s["encoded"].vlm_features), tf.aux_visual_proj(s["encoded"].aux_visual_inputs)
    np.testing.assert_array_equal(soft[0].numpy(), expected["soft_prompts"][i])
    check(vlm_proj[0], expected["tf_vlm_proj_out_step0"][i], spread, "tf_hidden_step0_0")  # block 0's input sums them
    check(aux_proj[0], expected["tf_aux_proj_out_step0"][i], spread, "tf_hidden_step0_0")
    check(s["action_encoder"][0][0], expected["tf_action_encoder_out_step0"][i], spread, "tf_action_encoder_out_step0")
    hidden0 = [s["hidden"][0][0]] + [s[f"block{j}"][0] for j in range(3)]
    last = [s["hidden"][-1][0]] + [s[f"block{j}"][-1] for j in range(3)]
    for j in range(4):
        check(hidden0[j][0], expected["tf_hidden_step0"][i, j], spread, f"tf_hidden_step0_{j}")
        check(last[j][0, :12], expected["tf_hidden_last_step_actions_only"][i, j], spread, f"tf_hidden_step0_{j}")
    check(s["final_norm"][0][0], expected["tf_final_norm_step0_actions"][i], spread, "tf_hidden_step0_3")
    calls = s["calls"]
    assert len(calls) == 10
    np.testing.assert_array_equal(np.stack([c[1][0].numpy() for c in calls]), expected["flow_times"][i])
    for step, (x_t_m, _t, pred) in enumerate(calls):
        check(s["time_emb"][step][0], expected["time_emb_per_step"][i, step], spread, "time_emb")
        check(s["x_t"][step][0], expected["flow_x_t"][i, step], spread, "flow_x_t")
        check(x_t_m[0], expected["flow_x_t_model_input"][i, step], spread, "flow_x_t")
        check(pred[0], expected["flow_pred_x0"][i, step], spread, "flow_pred_x0_per_step", step)
    check(calls[-1][2][0], expected["chunk_pre_sigmoid"][i], spread, "flow_pred_x0_per_step", 9)
    check(s["chunk"][0], expected["chunk_model_out"][i], spread, "chunk_model_out")
    n = loaded.model.config.n_action_steps
    check(s["chunk"][0, :n], expected["queued_actions_first_n"][i], spread, "chunk_model_out")
    check(s["chunk"][0, :n], expected["env_postproc_in"][i], spread, "chunk_model_out")  # IDENTITY unnormaliser


@pytest.mark.parametrize("i", range(3))
def test_env_actions(fixture, loaded, stages, i):
    inputs, expected, spread = fixture
    chunk = stages[i]["chunk"][0].numpy()
    env = actions.env_actions(chunk[:6])
    tol = FACTOR * spread["env_actions"]
    for want in (expected["env_actions"][i], expected["rollout_actions"][i], expected["env_actions_received_by_sim"][i]):
        assert env_action_distance(env, want) <= tol
    every = actions.env_actions(chunk)
    rot = np.concatenate([np.zeros((12, 3)), expected["chunk_rot6d_to_axis_angle_all_steps"][i], np.zeros((12, 1))], -1)
    assert env_action_distance(np.concatenate([np.zeros((12, 3)), every[:, 3:6], np.zeros((12, 1))], -1), rot) <= tol
    np.testing.assert_array_equal(every[:, 6], expected["chunk_gripper_env_all_steps"][i])


def _patched(mp: pytest.MonkeyPatch, name: str, inputs, loaded) -> dict:
    """Apply README variant ``name`` to this implementation as the same one-line edit; returns run() kwargs."""
    m, p = modeling, processing
    if name == "wrist_flipped_too":
        mp.setattr(p, "view_images", lambda frames, key: p.imagenet_normalize(flip_180(image_tensor(frames))))
    elif name == "no_flip":
        mp.setattr(p, "view_images", lambda frames, key: p.imagenet_normalize(image_tensor(frames)))
    elif name == "views_swapped":
        real = p.XVLAProcessor.images
        mp.setattr(p.XVLAProcessor, "images", lambda self, f: (real(self, f)[0].flip(1), real(self, f)[1]))
    elif name == "domain_id_0":
        mp.setattr(loaded.processor, "domain", 0)
    elif name == "rot6d_rows":
        real = p.libero_state
        mp.setattr(p, "libero_state", lambda pos, mat: real(pos, np.swapaxes(np.asarray(mat).reshape(-1, 3, 3), 1, 2)))
    elif name == "images_minus1_1":
        mp.setattr(p, "imagenet_normalize", lambda x: 2 * x - 1)
    elif name == "images_not_normalised":
        mp.setattr(p, "imagenet_normalize", lambda x: x)
    elif name == "time_ascending":
        mp.setattr(m, "time_grid", lambda steps: [i / steps for i in range(1, steps + 1)])
    elif name == "one_step_fewer":
        return {"steps": 9}
    elif name == "text_padding_masked":
        real = loaded.model.vlm.encode
        mask = torch.from_numpy(inputs["lang_attention_mask"][:1])
        mp.setattr(loaded.model.vlm, "encode", lambda embeds, _none: real(
            embeds, torch.cat([torch.ones(1, embeds.shape[1] - 64, dtype=torch.long), mask.long()], dim=1)))
    elif name == "causal_attention":
        mp.setattr(m, "attend", lambda q, k, v: torch.nn.functional.scaled_dot_product_attention(q, k, v, is_causal=True))
    elif name == "gripper_channels_not_zeroed":
        real = m.preprocess
        mp.setattr(m, "preprocess", lambda proprio, x_t: (real(proprio, x_t)[0], x_t))
    elif name == "visual_temporal_embed_omitted":
        embed = loaded.model.vlm.multi_modal_projector.visual_temporal_embed
        mp.setattr(embed, "forward", lambda x: torch.zeros_like(embed.pos_idx_to_embed[: x.shape[1]]))
    elif name == "image_pos_embed_omitted":
        mp.setattr(loaded.model.vlm.multi_modal_projector.image_position_embed, "forward",
                   lambda x, pixel_mask=None: torch.zeros_like(x))
    elif name == "gripper_threshold_0":
        mp.setattr(actions, "GRIPPER_THRESHOLD", 0.0)
    elif name == "rot6d_output_rows":
        real = actions.rot6d_to_matrix
        mp.setattr(actions, "rot6d_to_matrix", lambda r6d: np.swapaxes(real(r6d), 1, 2))
    else:
        raise AssertionError(name)
    return {}


VARIANTS = ["wrist_flipped_too", "no_flip", "views_swapped", "domain_id_0", "rot6d_rows", "images_minus1_1",
            "images_not_normalised", "time_ascending", "one_step_fewer", "text_padding_masked", "causal_attention",
            "gripper_channels_not_zeroed", "visual_temporal_embed_omitted", "image_pos_embed_omitted"]
OUTPUT_ONLY = ["gripper_threshold_0", "rot6d_output_rows"]


@pytest.mark.parametrize("name", VARIANTS + OUTPUT_ONLY)
def test_each_wrong_variant_is_rejected(fixture, loaded, name):
    inputs, expected, spread = fixture
    assert sorted(k.removeprefix("variant_").removesuffix("_env_actions") for k in expected
                  if k.startswith("variant_") and k.endswith("_env_actions")) == sorted(VARIANTS + OUTPUT_ONLY)
    chunk_tol, env_tol = FACTOR * spread["chunk_model_out"], FACTOR * spread["env_actions"]
    got = []
    with pytest.MonkeyPatch.context() as mp:
        kwargs = _patched(mp, name, inputs, loaded)
        for i in range(3):
            got.append(run(loaded, inputs, i, **kwargs))
    chunks, envs = np.stack([g[0] for g in got]), np.stack([g[1] for g in got])
    # The edit here is the reference's edit: it reproduces the variant's outputs ...
    assert env_action_distance(envs, expected[f"variant_{name}_env_actions"]) <= env_tol
    if name in OUTPUT_ONLY:  # the chunk is untouched, the env actions miss by >= 100x their tolerance
        assert np.abs(chunks - expected["chunk_model_out"]).max() <= chunk_tol
        assert env_action_distance(envs, expected["env_actions"]) >= 100 * env_tol
    else:  # ... and its chunk misses the expected one by >= 100x the tolerance
        assert np.abs(chunks - expected[f"variant_{name}_chunk_model_out"]).max() <= chunk_tol
        assert np.abs(chunks - expected["chunk_model_out"]).max() >= 100 * chunk_tol
