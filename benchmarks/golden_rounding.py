"""The golden fixtures' own float32 rounding, stage by stage: what the parity tests' tolerances rest on.

Each fixture was made by the reference code in float32 on one machine. Running our implementation in
float64 on the same inputs removes our side's rounding, so ``|ours64 - fixture|`` is the reference's own
float32 error (plus any real difference, which would show as a large figure). The table also gives
``|ours32 - fixture|`` on this machine's kernels; rerun it under ``ATEN_CPU_CAPABILITY=default`` and
``=avx2`` (and ``avx512`` where the CPU has it) to see the spread across kernel families. The tests keep
the float64 figures as constants and allow a stated multiple of them (tests/golden.py ``FACTOR``).

    .venv/bin/python benchmarks/golden_rounding.py [openvla|flower|oft ...]
"""

from __future__ import annotations

import copy
import os
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch

TESTS = Path(__file__).resolve().parents[1] / "tests"
sys.path.insert(0, str(TESTS))

Stage = tuple[str, Callable[[torch.nn.Module], torch.Tensor | np.ndarray], np.ndarray]


def _np(x: torch.Tensor | np.ndarray) -> np.ndarray:
    return x.detach().double().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x, np.float64)


def openvla_stages(folder: Path) -> Iterator[tuple[str, torch.nn.Module, list[Stage]]]:
    import test_openvla_parity as t
    from golden import golden_checkpoint

    from libero_ivra.policies.openvla import load_openvla

    checkpoint = golden_checkpoint(t.FIXTURE, ("config.json", "model.safetensors", "dataset_statistics.json",
                                               "generation_config.json"), folder)
    inputs, expected = dict(np.load(t.FIXTURE / "inputs.npz")), dict(np.load(t.FIXTURE / "expected.npz"))
    pixels = torch.from_numpy(inputs["pixel_values"])
    prompt = torch.from_numpy(inputs["input_ids_with_29871"])[None].repeat(4, 1)
    teacher = torch.from_numpy(np.concatenate([np.tile(inputs["input_ids_with_29871"], (4, 1)),
                                               expected["generated_tokens"][:, :-1]], axis=1))

    def features(m):
        return m.vision_backbone(pixels.to(m.dtype))[0]

    def forward(m):
        return m(prompt, pixels, output_hidden_states=True, logits_to_keep=1)

    for attn in ("sdpa", "eager"):
        stages: list[Stage] = [
            ("vision_features_first4", lambda m: features(m)[:, :4], expected["vision_features_first4"]),
            ("projector_features_first4", lambda m: m.projector(features(m))[:, :4], expected["projector_features_first4"]),
            ("last_position_logits", lambda m: forward(m).logits[:, -1], expected["last_position_logits"]),
            ("llm_hidden_states_layer0_input_img0", lambda m: forward(m).hidden_states[0][0],
             expected["llm_hidden_states_layer0_input_img0"]),
            ("llm_hidden_states_layer1_input_img0", lambda m: forward(m).hidden_states[1][0],
             expected["llm_hidden_states_layer1_input_img0"]),
            ("step_action_logits", lambda m: m(teacher, pixels, logits_to_keep=7).logits[:, :, 31744:32000],
             expected["step_action_logits"]),
        ]
        yield f"openvla[{attn}]", load_openvla(checkpoint, attn_implementation=attn), stages


def flower_stages(folder: Path) -> Iterator[tuple[str, torch.nn.Module, list[Stage]]]:
    import test_flower_parity as t

    from libero_ivra.ivra import IVRAInjector, affinity_weights
    from libero_ivra.policies.flower import load_flower
    from libero_ivra.policies.flower.modeling import Observation

    model, _ = load_flower(str(t.FIXTURE))
    inputs, expected = dict(np.load(t.FIXTURE / "inputs.npz")), dict(np.load(t.FIXTURE / "expected.npz"))
    images = torch.from_numpy(np.stack([inputs["static_uint8"], inputs["wrist_uint8"]], axis=1))
    ids = torch.from_numpy(inputs["input_ids"])[None].expand(3, -1)
    noise32 = torch.from_numpy(inputs["noise"])

    def dt(m):
        return next(m.parameters()).dtype

    def pixels(m):
        return m.preprocess(images).to(dt(m))

    def noise(m):
        return noise32.to(dt(m))

    def obs(m):
        return m.encode_observations(pixels(m), ids)

    def context(m):
        return m.head.project_context(obs(m).features)

    def sampler(m, observation=None):
        return t.record_sampler(m, observation or obs(m), noise(m))

    def hidden_states(m):
        seen = []
        hooks = [layer.register_forward_pre_hook(lambda _m, a: seen.append(a[0])) for layer in m.vlm.encoder.layers]
        try:
            final = obs(m).features
        finally:
            for hook in hooks:
                hook.remove()
        return torch.stack([*seen, final], 1)

    def corr(m, view):
        keys = m.image_tokens(pixels(m), "davit_keys")[1]
        unit = torch.nn.functional.normalize(keys, dim=-1, eps=1e-6)
        return (unit @ unit.transpose(-1, -2))[:, view]

    def ivra_obs(m):
        tokens, keys = m.image_tokens(pixels(m), "davit_keys")
        injector = IVRAInjector(m.vlm.encoder.layers, t.RELEASED_IVRA)
        try:
            with injector.visual_tokens(torch.tensor([[0, 16]] * 3), affinity_weights(keys, clip_negative=False)):
                return Observation(m.vlm.encode(m.sequence(tokens, ids), None), None)
        finally:
            injector.remove()

    stages: list[Stage] = [
        ("static_image_features", lambda m: m.image_tokens(pixels(m))[0][:, 0], expected["static_image_features"]),
        ("wrist_image_features", lambda m: m.image_tokens(pixels(m))[0][:, 1], expected["wrist_image_features"]),
        ("encoder_inputs_embeds", lambda m: m.sequence(m.image_tokens(pixels(m))[0], ids), expected["encoder_inputs_embeds"]),
        ("encoder_hidden_states", hidden_states, expected["encoder_hidden_states"]),
        ("features", lambda m: obs(m).features, expected["features"]),
        ("context", context, expected["context"]),
        ("velocity_t1", lambda m: m.head(noise(m), torch.ones(3, dtype=dt(m)), context(m)), expected["velocity_t1"]),
        ("velocity_t1_shared_noise", lambda m: m.head(noise(m)[:1].expand(3, -1, -1), torch.ones(3, dtype=dt(m)),
                                                      context(m)), expected["velocity_t1_shared_noise"]),
        ("z_inputs", lambda m: sampler(m)[0], expected["z_inputs"]),
        ("velocities", lambda m: sampler(m)[2], expected["velocities"]),
        ("actions_unclamped", lambda m: sampler(m)[3], expected["actions_unclamped"]),
        ("actions", lambda m: m(pixels(m), ids, noise(m)), expected["actions"]),
        ("ivra_corr_static", lambda m: corr(m, 0), expected["ivra_corr_static"]),
        ("ivra_corr_wrist", lambda m: corr(m, 1), expected["ivra_corr_wrist"]),
        ("ivra_features", lambda m: ivra_obs(m).features, expected["ivra_features"]),
        ("ivra_velocity_t1", lambda m: sampler(m, ivra_obs(m))[2][:, 0], expected["ivra_velocity_t1"]),
        ("ivra_velocities", lambda m: sampler(m, ivra_obs(m))[2], expected["ivra_velocities"]),
        ("ivra_actions_unclamped", lambda m: sampler(m, ivra_obs(m))[3], expected["ivra_actions_unclamped"]),
        ("ivra_actions", lambda m: m.sample(ivra_obs(m), noise(m)), expected["ivra_actions"]),
    ]
    yield "flower", model, stages


def oft_stages(folder: Path) -> Iterator[tuple[str, torch.nn.Module, list[Stage]]]:
    import test_oft_parity as t
    from golden import golden_checkpoint

    from libero_ivra.policies.oft import load_oft
    from libero_ivra.policies.oft.actions import suite_statistics, unnormalize_actions
    from libero_ivra.policies.oft.loading import load_statistics
    from libero_ivra.policies.openvla.actions import resolve_unnorm_key

    checkpoint = golden_checkpoint(t.FIXTURE, t.FILES, folder)
    statistics = load_statistics(checkpoint)
    action_stats, _ = suite_statistics(statistics, resolve_unnorm_key(statistics, "libero_goal"))
    inputs, expected = dict(np.load(t.FIXTURE / "inputs.npz")), dict(np.load(t.FIXTURE / "expected.npz"))

    def alone(m):
        return t.run_alone(m, inputs, expected, output_hidden_states=True)

    def cat(m, name):
        return torch.cat([getattr(out, name) for out in alone(m)[0]])

    stages: list[Stage] = [
        ("vision_features", lambda m: m.vision_backbone(torch.from_numpy(inputs["pixel_values"]).to(m.dtype))[0],
         expected["vision_features"]),
        ("proprio_token", lambda m: m.proprio_projector(torch.from_numpy(expected["proprio_normalized"]).to(m.dtype)),
         expected["proprio_token"]),
        ("inputs_embeds", lambda m: torch.cat([out.hidden_states[0] for out in alone(m)[0]]), expected["inputs_embeds"]),
        ("llm_layer_outputs", lambda m: torch.cat(alone(m)[1]), expected["llm_layer_outputs"]),
        ("actions_hidden_states", lambda m: cat(m, "actions_hidden_states"), expected["actions_hidden_states"]),
        ("normalized_actions", lambda m: cat(m, "normalized_actions"), expected["normalized_actions"]),
        ("actions", lambda m: unnormalize_actions(_np(cat(m, "normalized_actions")), action_stats), expected["actions"]),
    ]
    yield "oft", load_oft(checkpoint), stages
    causal = [("causal_normalized_actions", lambda m: cat(m, "normalized_actions"), expected["causal_normalized_actions"])]
    yield "oft[causal]", load_oft(checkpoint, bidirectional=False), causal


MODELS = {"openvla": openvla_stages, "flower": flower_stages, "oft": oft_stages}


@torch.no_grad()
def main(names: list[str]) -> None:
    torch.set_num_threads(1)
    kernels = os.environ.get("ATEN_CPU_CAPABILITY", "native")
    print(f"kernels: {kernels} (torch.backends.cpu.get_cpu_capability() = {torch.backends.cpu.get_cpu_capability()})")
    print(f"{'model':<16} {'stage':<38} {'|ours64 - fixture|':>19} {'|ours32 - fixture|':>19}")
    for name in names or list(MODELS):
        with tempfile.TemporaryDirectory() as folder:
            for label, model, stages in MODELS[name](Path(folder)):
                wide = copy.deepcopy(model).double()
                for stage, compute, want in stages:
                    rounding = np.abs(_np(compute(wide)) - want).max()
                    ours = np.abs(_np(compute(model)) - want).max()
                    print(f"{label:<16} {stage:<38} {rounding:>19.3e} {ours:>19.3e}")


if __name__ == "__main__":
    main(sys.argv[1:])
