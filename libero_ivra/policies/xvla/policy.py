"""X-VLA as a LIBERO policy on LeRobot's protocol with absolute end-effector control.

Per replanning step and slot, as ``lerobot-eval`` runs an X-VLA checkpoint (xvla.md 1-6): the
observation of ``processing.XVLAProcessor`` (the agent view alone turned 180 degrees, ImageNet
normalisation, the 20-D state from the controller's matrix, the text padded to 64), one chunk of
``num_denoising_steps`` x0-predicting calls, its first ``n_action_steps`` actions unnormalised and
converted to 7-D absolute targets (``actions.env_actions``), executed open loop with no clipping.
Noise: ``lerobot.noise.chunk_noise(episode seed, env step)`` of shape ``[chunk, 20]``; LeRobot's
``select_action`` ignores its ``noise`` argument and draws from the global RNG (xvla.md 5).

numerics ``strict``: every slot gets a forward of its own (``lerobot-eval`` with batch 1), so its
actions never depend on the batch. ``fast``: the slots of a step in one batch (the text is always
padded to 64, so no sample is padded for another).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from libero_ivra.errors import UserError
from libero_ivra.frames import Frames
from libero_ivra.hub import Checkpoint
from libero_ivra.policies.lerobot.policy import LeRobotChunkingPolicy, check_model_settings
from libero_ivra.policies.xvla.actions import env_actions
from libero_ivra.policies.xvla.config import ACTION_DIM
from libero_ivra.policies.xvla.loading import Loaded, load_xvla
from libero_ivra.policies.xvla.processing import STATE_KEYS, Inputs
from libero_ivra.presets import IVRAConfig, PolicyPreset, Protocol, Suite

#: Model settings of the preset (``[model]``) this package reads.
MODEL_SETTINGS = ("numerics", "n_action_steps", "num_denoising_steps")
ACTION_KEY = "action"


class XVLAPolicy(LeRobotChunkingPolicy):
    """Serves a batch of env slots with one X-VLA model."""

    applies_ivra = True

    def __init__(self, loaded: Loaded, protocol: Protocol, *, numerics: str, ivra: IVRAConfig,
                 n_action_steps: int | None = None, num_denoising_steps: int | None = None) -> None:
        super().__init__()
        self.loaded = loaded
        self.model = loaded.model
        cfg = self.model.config
        missing = [c for c in loaded.processor.cameras if c not in protocol.cameras]
        if missing:
            raise UserError(f"X-VLA needs the camera {missing[0]!r}, which the preset does not render")
        lacking = [k for k in STATE_KEYS if k not in protocol.state]
        if lacking:
            raise UserError(f"X-VLA reads the state {', '.join(STATE_KEYS)}; the preset hands {list(protocol.state)}")
        if protocol.rotate_180:
            raise UserError("X-VLA turns the agent view itself (the wrist view is used as rendered): "
                            "set rotate_180 = false in the preset")
        self.serve(protocol, numerics=numerics, chunk_size=cfg.chunk_size, noise_shape=(cfg.chunk_size, ACTION_DIM),
                   n_action_steps=cfg.n_action_steps if n_action_steps is None else n_action_steps)
        self.num_steps = cfg.num_denoising_steps if num_denoising_steps is None else num_denoising_steps
        if self.num_steps < 1:
            raise UserError(f"num_denoising_steps must be at least 1, got {self.num_steps}")
        self.ivra = ivra
        self.configure_ivra(ivra)

    @property
    def device(self) -> torch.device:
        return self.model.transformer.pos_emb.device

    def configure_ivra(self, ivra: IVRAConfig) -> None:
        try:
            self.model.configure_ivra(ivra)
        except ValueError as e:
            raise UserError(f"X-VLA IVRA settings: {e}") from None
        self.ivra = ivra

    def inputs(self, frames: Sequence[Frames], instructions: Sequence[str]) -> Inputs:
        batch = self.loaded.processor(frames, instructions)
        d = self.device
        return Inputs(batch.pixel_values.to(d), batch.image_mask.to(d), batch.input_ids.to(d), batch.proprio.to(d),
                      batch.domain_id.to(d))

    @torch.inference_mode()
    def sample(self, frames: Sequence[Frames], instructions: Sequence[str], noise: torch.Tensor) -> np.ndarray:
        """One model call: ``[B, n_action_steps, 7]`` env actions, float64."""
        b = self.inputs(frames, instructions)
        chunk = self.model(b.pixel_values, b.image_mask, b.input_ids, b.proprio, b.domain_id, noise.to(self.device),
                           self.num_steps)
        queued = chunk[:, : self.n_action_steps].to(torch.float32).cpu()
        queued = self.loaded.processors.unnormalizer.unnormalize(ACTION_KEY, queued)
        return np.stack([env_actions(c) for c in queued.numpy()]).astype(np.float64)


def check_policy(preset: PolicyPreset, *, suite: Suite, checkpoint: Checkpoint, ivra: IVRAConfig) -> None:
    """What ``build_policy`` refuses before loading: unknown settings (X-VLA's config and IVRA settings are
    checked when it loads)."""
    check_model_settings(preset, MODEL_SETTINGS, "X-VLA")


def build_policy(preset: PolicyPreset, *, suite: Suite, checkpoint: Checkpoint, ivra: IVRAConfig,
                 device: torch.device) -> XVLAPolicy:
    """X-VLA for a suite from a resolved checkpoint folder."""
    model = check_model_settings(preset, MODEL_SETTINGS, "X-VLA")
    loaded = load_xvla(checkpoint.folder, device=device)
    steps = {k: v for k, v in model.items() if k in ("n_action_steps", "num_denoising_steps")}
    settings = loaded.model.config.with_settings(steps, f"model preset {preset.name!r}")
    return XVLAPolicy(loaded, preset.protocol, numerics=preset.numerics, ivra=ivra,
                      n_action_steps=settings.n_action_steps, num_denoising_steps=settings.num_denoising_steps)
