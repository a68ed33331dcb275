"""π0.5 as a LIBERO policy on LeRobot's protocol: chunks of ``n_action_steps`` executed open loop.

``lerobot-eval`` (``lerobot_eval.py:162-189``; ``modeling_pi05.py:1202-1217``): the policy is asked every
step; a chunk of 50 is sampled when its queue is empty and its first ``n_action_steps`` actions are
executed one per step, so frames are read only on replanning steps. The published 97.5 was measured
with ``--policy.n_action_steps=10`` (libero.mdx:146-158); the preset sets 10, the checkpoints' config
says 50. The flow noise of each chunk is ``lerobot.noise.chunk_noise(episode seed, step)``.

numerics ``strict``: one forward per slot, as ``lerobot-eval``'s one-episode rollouts see it, so a
slot's actions do not depend on the batch; ``fast``: all slots needing a chunk in one forward (π0.5's
prompts are padded to 200 tokens, so the batch has one shape, but batched matrix products may still
round differently in the last bits).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from libero_ivra.errors import UserError
from libero_ivra.frames import Frames
from libero_ivra.ivra import IVRAInjector
from libero_ivra.policies.lerobot.observation import STATE_KEYS, libero_state
from libero_ivra.policies.lerobot.policy import LeRobotChunkingPolicy
from libero_ivra.policies.pi05.modeling import PI05Model
from libero_ivra.policies.pi05.processing import Pi05Processor
from libero_ivra.presets import IVRAConfig, Protocol

#: IVRA affinity sources of π0.5: SigLIP's last hidden state (after its post-layernorm), 256 per camera.
IVRA_SOURCES = ("siglip_last",)


class Pi05Policy(LeRobotChunkingPolicy):
    def __init__(self, model: PI05Model, processor: Pi05Processor, protocol: Protocol, *, n_action_steps: int,
                 numerics: str, ivra: IVRAConfig | None = None) -> None:
        super().__init__()
        config = processor.config
        if not 1 <= n_action_steps <= config.chunk_size:
            raise UserError(f"π0.5 n_action_steps must lie in 1..{config.chunk_size}, got {n_action_steps}")
        if len(protocol.cameras) < len(config.image_keys):
            raise UserError(f"π0.5 checkpoint reads {len(config.image_keys)} cameras, the preset renders "
                            f"{len(protocol.cameras)}")
        missing = [k for k in STATE_KEYS if k not in protocol.state]
        if missing:
            raise UserError(f"π0.5 needs the robot state {', '.join(missing)}; the preset's protocol lacks it")
        self.model = model
        self.processor = processor
        # protocol camera i feeds the checkpoint's i-th image key (agentview -> image, wrist -> image2)
        self.cameras = dict(zip(config.image_keys, protocol.cameras))
        self.n_action_steps = n_action_steps
        self.numerics = numerics
        self.noise_shape = (config.chunk_size, config.max_action_dim)
        self.ivra = IVRAConfig()
        self.injector: IVRAInjector | None = None
        if ivra is not None:
            self.configure_ivra(ivra)

    @property
    def device(self) -> torch.device:
        return self.model.model.action_in_proj.weight.device

    def configure_ivra(self, ivra: IVRAConfig) -> None:
        check_ivra(ivra)
        if self.injector is not None:
            self.injector.remove()
            self.injector = None
        self.ivra = ivra
        if ivra.enabled:
            try:
                self.injector = IVRAInjector(self.model.model.vlm.language_model.layers, ivra)
            except ValueError as e:
                raise UserError(f"π0.5 IVRA settings: {e}") from None

    def inputs(self, frames: Sequence[Frames], instructions: Sequence[str]):
        images = {key: np.stack([np.asarray(f[cam], dtype=np.uint8) for f in frames]) for key, cam in self.cameras.items()}
        state = libero_state(*(np.stack([np.asarray(f[k], dtype=np.float64) for f in frames]) for k in STATE_KEYS))
        return self.processor.inputs(images, state, list(instructions))

    @torch.inference_mode()
    def sample(self, frames: Sequence[Frames], instructions: Sequence[str], noise: torch.Tensor) -> np.ndarray:
        """One model call: ``[B, n_action_steps, 7]`` float64 env actions."""
        batch = self.inputs(frames, instructions)
        device = self.device
        chunk = self.model.model.sample_actions(
            batch.images.to(device), batch.image_masks.to(device), batch.tokens.to(device),
            batch.token_mask.to(device), noise.to(device), ivra=self.injector)
        return self.processor.actions(chunk.cpu())[:, : self.n_action_steps].double().numpy()

    def close(self) -> None:
        self.configure_ivra(IVRAConfig())


def check_ivra(ivra: IVRAConfig) -> None:
    """The IVRA settings π0.5 takes (the layers are checked against the VLM's depth by the injector)."""
    if ivra.source and ivra.source not in IVRA_SOURCES:
        raise UserError(f"unknown π0.5 IVRA source {ivra.source!r}; use {', '.join(IVRA_SOURCES)}")
    if ivra.enabled and ivra.spans != "patches":
        raise UserError("π0.5 IVRA mixes each camera's 256 patch tokens (spans = 'patches')")
