"""The OpenVLA LIBERO policy: observation pipeline, batched model call, gripper post-processing.

Follows openvla/openvla ``experiments/robot/libero/run_libero_eval.py``: the agentview frame
(already rotated by the environment layer) goes through the JPEG / Lanczos / center-crop
pipeline, the processor, greedy decoding and ``normalize_gripper_action`` +
``invert_gripper_action``. All slots that need an action go to the model in one call, which
decodes them one at a time (strict numerics) or in one padded batch (fast).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from libero_ivra.presets import IVRAConfig, PolicyPreset, Protocol, Suite
from libero_ivra.policies.base import Frames, Policy
from libero_ivra.hub import Checkpoint
from libero_ivra.policies.openvla.actions import check_bounds, postprocess_gripper, resolve_unnorm_key
from libero_ivra.policies.openvla.loading import load_config, load_from_folder
from libero_ivra.policies.openvla.modeling import OpenVLA
from libero_ivra.policies.prismatic.observation import libero_preprocess
from libero_ivra.policies.prismatic.policy import check_llm_layers, check_settings, release_model
from libero_ivra.policies.prismatic.processing import PrismaticProcessor

_MODEL_SETTINGS = ("center_crop", "numerics")


class OpenVLAPolicy(Policy):
    """Greedy OpenVLA on the first camera of the protocol; nothing stochastic, so ``reset`` keeps no state."""

    def __init__(
        self,
        model: OpenVLA,
        processor: PrismaticProcessor,
        protocol: Protocol,
        unnorm_key: str,
        center_crop: bool = True,
        ivra: IVRAConfig | None = None,
    ) -> None:
        self.cameras = tuple(protocol.cameras)
        self.image_size = protocol.image_size
        self.model: OpenVLA | None = model
        self.processor = processor
        self.center_crop = center_crop
        self.unnorm_key = resolve_unnorm_key(model.norm_stats, unnorm_key)
        self._prompts: dict[str, torch.Tensor] = {}
        model.configure_ivra(ivra)

    def reset(self, slot: int, seed: int) -> None:
        """Greedy decoding keeps no per-episode state."""

    def _input_ids(self, instruction: str) -> torch.Tensor:
        if instruction not in self._prompts:
            self._prompts[instruction] = self.processor.input_ids([instruction])[0]
        return self._prompts[instruction]

    def act(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        camera = self.cameras[0]
        images = [libero_preprocess(f[camera], crop=self.center_crop) for f in frames]
        pixel_values = self.processor.pixel_values(images)
        input_ids = [self._input_ids(text) for text in instructions]
        actions = self.model.predict_action(input_ids, pixel_values, self.unnorm_key)
        return postprocess_gripper(actions)

    def close(self) -> None:
        """Detach IVRA and drop the model, returning its GPU memory."""
        release_model(self)


def _checked_config(preset: PolicyPreset, suite: Suite, checkpoint: Checkpoint, ivra: IVRAConfig):
    """The config and the suite's action-statistics key, once the settings, statistics and IVRA layers pass."""
    check_settings(preset, ivra, _MODEL_SETTINGS, "OpenVLA")
    config = load_config(checkpoint.folder, checkpoint.local)
    unnorm_key = resolve_unnorm_key(config.norm_stats, suite.checkpoint_suite)
    entry = config.norm_stats[unnorm_key]
    check_bounds(entry.get("action") if isinstance(entry, dict) else None, 7, f"action statistics {unnorm_key!r}")
    check_llm_layers(config, ivra)
    return config, unnorm_key


def check_policy(preset: PolicyPreset, *, suite: Suite, checkpoint: Checkpoint, ivra: IVRAConfig) -> None:
    """What ``build_policy`` refuses before it reads weights: settings, statistics, IVRA against the depth."""
    _checked_config(preset, suite, checkpoint, ivra)


def build_policy(
    preset: PolicyPreset, *, suite: Suite, checkpoint: Checkpoint, ivra: IVRAConfig, device: torch.device
) -> OpenVLAPolicy:
    """The OpenVLA policy for a suite: bf16 on CUDA, float32 on CPU, in the preset's numerics mode."""
    config, unnorm_key = _checked_config(preset, suite, checkpoint, ivra)
    folder = checkpoint.folder
    processor = PrismaticProcessor.from_pretrained(folder)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    model = load_from_folder(folder, config, device=device, dtype=dtype, attn_implementation="sdpa")
    model.set_numerics(preset.numerics)
    return OpenVLAPolicy(
        model,
        processor,
        preset.protocol,
        unnorm_key=unnorm_key,
        center_crop=bool(preset.model.get("center_crop", True)),
        ivra=ivra,
    )
