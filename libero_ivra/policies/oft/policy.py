"""OpenVLA-OFT as a LIBERO policy: two cameras and the robot state in, 8-action chunks out.

Follows moojink/openvla-oft ``experiments/robot/libero/run_libero_eval.py``: the third-person and
wrist frames (already rotated by the environment layer) each go through the JPEG / Lanczos /
centre-crop pipeline and the processor; the 8-D proprio (eef position, axis-angle of the eef
quaternion, gripper qpos) is normalised with the suite's statistics; the model predicts a
normalised chunk, un-normalised with q01/q99 and the mask; each action then gets
``normalize_gripper_action(binarize=True)`` + ``invert_gripper_action``. The chunk is executed
open loop (``ChunkingPolicy``), so frames and state are read only on replanning steps.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch

from libero_ivra.errors import UserError
from libero_ivra.presets import IVRAConfig, PolicyPreset, Protocol, Suite
from libero_ivra.policies.base import ChunkingPolicy, Frames
from libero_ivra.hub import Checkpoint
from libero_ivra.policies.oft.actions import (
    PROPRIO_KEYS, normalize_proprio, proprio_state, suite_statistics, unnormalize_actions,
)
from libero_ivra.policies.oft.loading import load_oft, load_processor, load_statistics
from libero_ivra.policies.oft.modeling import NUM_ACTIONS_CHUNK, OpenVLAOFT
from libero_ivra.policies.openvla.actions import postprocess_gripper, resolve_unnorm_key
from libero_ivra.policies.prismatic.observation import libero_preprocess
from libero_ivra.policies.prismatic.loading import read_config
from libero_ivra.policies.prismatic.policy import check_llm_layers, check_settings, release_model
from libero_ivra.policies.prismatic.processing import PrismaticProcessor

#: num_images_in_input: the third-person camera, then the wrist camera.
NUM_IMAGES = 2
_MODEL_SETTINGS = ("center_crop", "chunk", "numerics")


def check_setup(protocol: Protocol, chunk: object) -> None:
    """What the protocol must hand the policy and the chunk it may execute; a one-line error otherwise."""
    if len(protocol.cameras) != NUM_IMAGES:
        raise UserError(f"OpenVLA-OFT reads {NUM_IMAGES} cameras (third-person, wrist), the preset renders "
                        f"{len(protocol.cameras)}")
    missing = [k for k in PROPRIO_KEYS if k not in protocol.state]
    if missing:
        raise UserError(f"OpenVLA-OFT needs the robot state {', '.join(PROPRIO_KEYS)}; the preset's state lacks "
                        f"{', '.join(missing)}")
    if isinstance(chunk, bool) or not isinstance(chunk, int) or not 1 <= chunk <= NUM_ACTIONS_CHUNK:
        raise UserError(f"OpenVLA-OFT chunk must be an integer in 1..{NUM_ACTIONS_CHUNK}, got {chunk!r}")


class OFTPolicy(ChunkingPolicy):
    """OpenVLA-OFT on the protocol's two cameras and robot state; nothing stochastic."""

    def __init__(
        self,
        model: OpenVLAOFT,
        processor: PrismaticProcessor,
        protocol: Protocol,
        *,
        unnorm_key: str,
        action_stats: Mapping,
        proprio_stats: Mapping,
        chunk: int = NUM_ACTIONS_CHUNK,
        center_crop: bool = True,
        ivra: IVRAConfig | None = None,
    ) -> None:
        super().__init__()
        check_setup(protocol, chunk)
        self.cameras = tuple(protocol.cameras)
        self.image_size = protocol.image_size
        self.state_keys = tuple(protocol.state)
        self.model: OpenVLAOFT | None = model
        self.processor = processor
        self.unnorm_key = unnorm_key
        self.action_stats = dict(action_stats)
        self.proprio_stats = dict(proprio_stats)
        self.chunk = chunk
        self.center_crop = center_crop
        self._prompts: dict[str, torch.Tensor] = {}
        model.configure_ivra(ivra)

    def images(self, frame: Frames) -> list[np.ndarray]:
        """The 224 x 224 images the processor receives, one per camera in the protocol's order."""
        return [libero_preprocess(frame[camera], crop=self.center_crop) for camera in self.cameras]

    def pixel_values(self, frames: Sequence[Frames]) -> torch.Tensor:
        """``[B, 12, 224, 224]``: per sample the third-person image's 6 channels, then the wrist's."""
        images = [image for frame in frames for image in self.images(frame)]
        pixels = self.processor.pixel_values(images)
        return pixels.reshape(len(frames), -1, *pixels.shape[2:])

    def proprio(self, frames: Sequence[Frames]) -> torch.Tensor:
        """``[B, 8]`` normalised proprio, float32 (the reference's ``torch.Tensor(proprio)``)."""
        states = np.stack([normalize_proprio(proprio_state(frame), self.proprio_stats) for frame in frames])
        return torch.from_numpy(states.astype(np.float32))

    def input_ids(self, instruction: str) -> torch.Tensor:
        if instruction not in self._prompts:
            self._prompts[instruction] = self.processor.input_ids([instruction])[0]
        return self._prompts[instruction]

    def predict_chunks(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        """``[len(slots), chunk, 7]`` env actions: un-normalised, gripper binarised and inverted."""
        normalized = self.model.predict_normalized([self.input_ids(text) for text in instructions],
                                                   self.pixel_values(frames), self.proprio(frames))
        actions = unnormalize_actions(normalized.float().cpu().numpy(), self.action_stats)
        return postprocess_gripper(actions)[:, : self.chunk]

    def close(self) -> None:
        """Detach IVRA and drop the model, returning its GPU memory."""
        release_model(self)


def _checked(preset: PolicyPreset, suite: Suite, checkpoint: Checkpoint, ivra: IVRAConfig):
    """The chunk, the statistics key and the suite's statistics, once settings, set-up, statistics and
    IVRA's layers (against the config's Llama depth) pass."""
    check_settings(preset, ivra, _MODEL_SETTINGS, "OpenVLA-OFT")
    chunk = preset.model.get("chunk", NUM_ACTIONS_CHUNK)
    check_setup(preset.protocol, chunk)
    statistics = load_statistics(checkpoint.folder)
    key = resolve_unnorm_key(statistics, suite.checkpoint_suite)
    stats = suite_statistics(statistics, key)
    check_llm_layers(read_config(checkpoint.folder), ivra)
    return chunk, key, stats


def check_policy(preset: PolicyPreset, *, suite: Suite, checkpoint: Checkpoint, ivra: IVRAConfig) -> None:
    """What ``build_policy`` refuses before it reads weights."""
    _checked(preset, suite, checkpoint, ivra)


def build_policy(
    preset: PolicyPreset, *, suite: Suite, checkpoint: Checkpoint, ivra: IVRAConfig, device: torch.device
) -> OFTPolicy:
    """The OpenVLA-OFT policy for a suite: bf16 on CUDA, float32 on CPU, in the preset's numerics mode."""
    chunk, key, (action_stats, proprio_stats) = _checked(preset, suite, checkpoint, ivra)
    folder = checkpoint.folder
    processor = load_processor(folder)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    model = load_oft(folder, device=device, dtype=dtype)
    model.set_numerics(preset.numerics)
    return OFTPolicy(
        model,
        processor,
        preset.protocol,
        unnorm_key=key,
        action_stats=action_stats,
        proprio_stats=proprio_stats,
        chunk=chunk,
        center_crop=bool(preset.model.get("center_crop", True)),
        ivra=ivra,
    )
