"""X-VLA as a LIBERO policy: raw observations to env actions against the fixture, chunk noise from
the episode seed and step, strict batch invariance, IVRA on the agent view's patch tokens in the
encoder only, the affinity figure's inputs, and one-line errors for what a user can fix."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from libero_ivra.errors import UserError
from libero_ivra.policies.lerobot import chunk_noise
from libero_ivra.policies.xvla import XVLAPolicy, load_xvla
from libero_ivra.policies.xvla.modeling import AGENT_PATCH_START
from libero_ivra.policies.xvla.processing import DEFAULT_DOMAIN_ID, domain_id
from libero_ivra.presets import IVRAConfig, load_policy_preset
from test_xvla_parity import FIXTURE, env_action_distance, frames_of

PROMPTS = ["put the bowl on the plate", "open the middle drawer of the cabinet", "turn on the stove"]
#: The preset's setting on the fixture's 2-layer encoder.
IVRA = dataclasses.replace(load_policy_preset("xvla").ivra, enabled=True)


@pytest.fixture(scope="module")
def loaded(torch_one_thread):
    return load_xvla(FIXTURE)


@pytest.fixture(scope="module")
def arrays():
    return dict(np.load(FIXTURE / "inputs.npz")), dict(np.load(FIXTURE / "expected.npz"))


def policy(loaded, numerics="strict", ivra=IVRAConfig()) -> XVLAPolicy:
    return XVLAPolicy(loaded, load_policy_preset("xvla").protocol, numerics=numerics, ivra=ivra)


def test_env_actions_from_raw_observations_match_the_reference(loaded, arrays):
    inputs, expected = arrays
    p = policy(loaded)
    spread = json.loads((FIXTURE / "fixture_meta.json").read_text())["fp64_minus_fp32_max_abs"]["env_actions"]
    for i in range(3):
        p.reset(0, seed=i)
        p.noise = lambda slots, i=i: torch.from_numpy(inputs["noise"][i:i + 1])
        got = np.stack([p.act([0], [frames_of(inputs, i)], [str(inputs["task"][i])])[0] for _ in range(6)])
        assert env_action_distance(got, expected["env_actions_received_by_sim"][i]) <= 4 * spread
    assert p.observes_next(0)  # the 6 queued actions are spent: the next step replans


def test_noise_comes_from_the_episode_seed_and_the_step(loaded, arrays):
    inputs, _ = arrays
    p = policy(loaded)
    p.reset(5, seed=123)
    drawn = []
    real = p.noise
    p.noise = lambda slots: drawn.append([p._steps[s] for s in slots]) or real(slots)
    for _ in range(7):
        p.act([5], [frames_of(inputs, 0)], PROMPTS[:1])
    assert drawn == [[0], [6]]  # a chunk at step 0, the next when the 6 queued actions are spent
    assert torch.equal(real([5]), chunk_noise(123, 7, (12, 20))[None])


def test_strict_chunks_are_bit_identical_alone_and_in_mixed_batches(loaded, arrays):
    inputs, _ = arrays
    p = policy(loaded, "strict")
    frames = [frames_of(inputs, i) for i in range(3)]
    noise = torch.stack([chunk_noise(i, 0, (12, 20)) for i in range(3)])
    alone = [p.sample([frames[i]], [PROMPTS[i]], noise[i:i + 1]) for i in range(3)]
    for order in ([0, 1, 2], [2, 0, 1]):
        for s in range(3):
            p.reset(s, seed=order[s])
        p.noise = lambda slots, order=order: noise[[order[s] for s in slots]]
        got = p.predict_chunks([0, 1, 2], [frames[i] for i in order], [PROMPTS[i] for i in order])
        for s, i in enumerate(order):
            np.testing.assert_array_equal(got[s], alone[i][0])
    fast = policy(loaded, "fast")
    fast.noise = lambda slots: noise
    got = fast.predict_chunks([0, 1, 2], frames, PROMPTS)  # one batch: float32 sums in another order
    assert env_action_distance(got, np.concatenate(alone)) < 1e-3


def test_ivra_mixes_the_agent_views_patch_tokens_in_the_encoder_only(loaded, arrays):
    inputs, _ = arrays
    frames, noise = [frames_of(inputs, 0)], chunk_noise(0, 0, (12, 20))[None]
    off = policy(loaded).sample(frames, PROMPTS[:1], noise)
    np.testing.assert_array_equal(policy(loaded, ivra=dataclasses.replace(IVRA, lam=0.0)).sample(frames, PROMPTS[:1], noise),
                                  off)
    p = policy(loaded, ivra=IVRA)
    assert np.abs(p.sample(frames, PROMPTS[:1], noise) - off).max() > 1e-3
    model, batch = p.model, p.inputs(frames, PROMPTS[:1])
    layer = model.vlm.encoder.layers[-1]
    outputs, encoded = {}, {}
    for enabled in (False, True):
        p.configure_ivra(dataclasses.replace(IVRA, enabled=enabled))
        handle = layer.register_forward_hook(lambda _m, _a, o, e=enabled: outputs.__setitem__(e, o[0] if isinstance(o, tuple) else o))
        with torch.inference_mode():
            encoded[enabled] = model.encode(batch.pixel_values, batch.image_mask, batch.input_ids)
        handle.remove()
    g = model.grid(256, 256)[0]
    span = slice(AGENT_PATCH_START, AGENT_PATCH_START + g * g)
    changed = (outputs[True] - outputs[False]).abs().amax(dim=-1)[0]
    assert changed[span].min() > 0  # every agent-view patch token is mixed ...
    assert changed[: span.start].max() == 0 and changed[span.stop:].max() == 0  # ... its pooled token and the text not
    torch.testing.assert_close(encoded[True].aux_visual_inputs, encoded[False].aux_visual_inputs, rtol=0, atol=0)


def test_ivra_settings_xvla_cannot_honour_are_one_line(loaded):
    with pytest.raises(UserError, match="X-VLA mixes the agent view's patch tokens"):
        policy(loaded, ivra=dataclasses.replace(IVRA, spans="released"))
    with pytest.raises(UserError, match="unknown X-VLA IVRA source 'siglip_last'"):
        policy(loaded, ivra=dataclasses.replace(IVRA, source="siglip_last"))
    with pytest.raises(UserError, match="set rotate_180 = false"):
        XVLAPolicy(loaded, dataclasses.replace(load_policy_preset("xvla").protocol, rotate_180=True), numerics="strict",
                   ivra=IVRAConfig())


def test_affinity_views_the_agent_view_on_the_davit_grid(loaded, arrays):
    from libero_ivra.policies.xvla.affinity import affinity_views

    inputs, _ = arrays
    (view,) = affinity_views(policy(loaded), frames_of(inputs, 0), PROMPTS[0], IVRA)
    assert view.name == "agentview" and view.grid == 8
    assert view.image.shape == (256, 256, 3) and view.image.dtype == np.uint8
    np.testing.assert_array_equal(view.image, inputs["env_agentview_image_uint8"][0, ::-1, ::-1])  # as the model sees it
    assert view.encoder.shape == (64, 32) and view.llm_off.shape == view.llm_on.shape == (64, 32)
    assert np.abs(view.llm_on - view.llm_off).max() > 1e-4


def _write_weights(folder: Path, change) -> None:
    tensors = load_file(folder / "model.safetensors")
    change(tensors)
    save_file(tensors, str(folder / "model.safetensors"))


def _edit_json(folder: Path, name: str, change) -> None:
    data = json.loads((folder / name).read_text())
    change(data)
    (folder / name).write_text(json.dumps(data))


@pytest.mark.parametrize("damage, message", [
    (lambda d: (d / "policy_preprocessor.json").unlink(), "lacks policy_preprocessor.json"),
    (lambda d: shutil.rmtree(d / "bart_tokenizer_tiny"), "X-VLA tokenizer 'bart_tokenizer_tiny'"),
    (lambda d: _edit_json(d, "config.json", lambda c: c.update(type="smolvla")), "holds a LeRobot 'smolvla' policy, not 'xvla'"),
    (lambda d: _edit_json(d, "config.json", lambda c: c.update(action_mode="joint")),
     "action_mode 'joint': only 'ee6d' \\(the LIBERO release\\) is implemented"),
    (lambda d: _edit_json(d, "config.json", lambda c: c.update(num_denoising_steps=0)), "num_denoising_steps 0 must be >= 1"),
    (lambda d: _edit_json(d, "config.json", lambda c: c.update(depth=4)),
     "lacks 12 weight\\(s\\) the model needs: transformer.blocks.3"),
    (lambda d: _write_weights(d, lambda t: t.pop("model.transformer.norm.weight")),
     "lacks 1 weight\\(s\\) the model needs: transformer.norm.weight"),
    (lambda d: _write_weights(d, lambda t: t.update({"model.vlm.language_model.model.decoderx.w": torch.zeros(1)})),
     "holds 1 weight\\(s\\) this model does not have: model.vlm.language_model.model.decoderx.w"),
    (lambda d: _write_weights(d, lambda t: t.update({"model.vlm.language_model.model.shared.weight": torch.zeros(400, 32)})),
     "should be the same tied token embedding but differ"),
])
def test_a_damaged_checkpoint_is_one_line(tmp_path, monkeypatch, damage, message):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    folder = tmp_path / "ckpt"
    shutil.copytree(FIXTURE, folder)
    damage(folder)
    with pytest.raises(UserError, match=message) as e:
        load_xvla(folder)
    assert "\n" not in str(e.value)


def test_the_domain_id_without_a_domain_step_is_lerobots_default(tmp_path, caplog):
    assert domain_id(FIXTURE) == 3
    folder = tmp_path / "ckpt"
    shutil.copytree(FIXTURE, folder)
    _edit_json(folder, "policy_preprocessor.json",
               lambda p: p.update(steps=[s for s in p["steps"] if s["registry_name"] != "xvla_add_domain_id"]))
    assert domain_id(folder) == DEFAULT_DOMAIN_ID == 0
    assert "has no xvla_add_domain_id step; the model gets domain 0" in caplog.text


def test_absolute_control_is_a_protocol_setting_stated_only_when_absolute(tmp_path):
    import tomllib

    from libero_ivra.presets import Protocol
    from libero_ivra.presets.protocol import read_protocol

    p = load_policy_preset("xvla").protocol
    assert p.control == "absolute" and p.to_dict()["control"] == "absolute"
    assert Protocol.from_dict(p.to_dict()) == p  # a stored run reads it back
    assert "control" not in load_policy_preset("pi05").protocol.to_dict()  # delta protocols keep their hashes
    table = tomllib.loads((Path(__file__).parents[1] / "libero_ivra/presets/policies/xvla.toml").read_text())["protocol"]
    with pytest.raises(UserError, match="control must be one of delta, absolute, got 'joint'"):
        read_protocol({**table, "control": "joint"}, "preset x")
