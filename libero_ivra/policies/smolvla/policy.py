"""SmolVLA as a LIBERO policy on LeRobot's protocol.

Per replanning step and slot, as ``lerobot-eval`` runs it (reference/smolvla.md 3-5): the frames
(already turned 180 degrees by the environment layer, ``rotate_180``) as float32 / 255, the 8-D
state normalised, the task with ``"\\n"`` appended, tokenised (max 48, right padding to the longest),
one chunk sampled, its first ``n_action_steps`` actions unnormalised and executed open loop, with
no clipping. Noise: ``lerobot.noise.chunk_noise(episode seed, env step)``.

numerics ``strict``: every slot gets a forward of its own (``lerobot-eval`` with batch 1 sees the
same shapes), so its actions never depend on which other episodes share the batch. ``fast``: the
slots of a step in one right-padded batch.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from libero_ivra.errors import UserError
from libero_ivra.frames import Frames
from libero_ivra.presets import IVRAConfig, PolicyPreset, Protocol, Suite
from libero_ivra.hub import Checkpoint
from libero_ivra.policies.lerobot import STATE_KEYS, image_tensor, libero_state
from libero_ivra.policies.lerobot.config import ACTION_KEY, STATE_KEY
from libero_ivra.policies.lerobot.policy import LeRobotChunkingPolicy, check_model_settings
from libero_ivra.policies.smolvla import ivra as smolvla_ivra
from libero_ivra.policies.smolvla.config import CAMERA_KEYS
from libero_ivra.policies.smolvla.loading import Loaded, load_smolvla, policy_config, vlm_layer_count

#: Model settings of the preset (``[model]``) this package reads.
MODEL_SETTINGS = ("numerics", "n_action_steps", "num_steps")


def prompt(instruction: str) -> str:
    """``SmolVLANewLineProcessor``: the task with a trailing newline."""
    return instruction if instruction.endswith("\n") else f"{instruction}\n"


class SmolVLAPolicy(LeRobotChunkingPolicy):
    """Serves a batch of env slots with one SmolVLA model."""

    def __init__(self, loaded: Loaded, protocol: Protocol, *, numerics: str, ivra: IVRAConfig,
                 n_action_steps: int | None = None, num_steps: int | None = None) -> None:
        super().__init__()
        self.loaded = loaded
        self.model = loaded.model
        cfg = self.model.config
        by_key = {key: cam for cam, key in CAMERA_KEYS.items()}
        unknown = [k for k in cfg.image_keys if k not in by_key]
        if unknown:
            raise UserError(f"SmolVLA checkpoint image input {unknown[0]!r} is none of LeRobot's LIBERO cameras "
                            f"({', '.join(CAMERA_KEYS.values())})")
        self.views = tuple(by_key[k] for k in cfg.image_keys)
        missing = [c for c in self.views if c not in protocol.cameras]
        if missing:
            raise UserError(f"SmolVLA needs the camera {missing[0]!r}, which the preset does not render")
        if tuple(protocol.state) != STATE_KEYS:
            raise UserError(f"SmolVLA reads the state {', '.join(STATE_KEYS)}; the preset hands {list(protocol.state)}")
        if cfg.state_dim != 8:
            raise UserError(f"SmolVLA checkpoint wants a {cfg.state_dim}-D state; LeRobot's LIBERO state has 8")
        self.serve(protocol, numerics=numerics, chunk_size=cfg.chunk_size, noise_shape=(cfg.chunk_size, cfg.max_action_dim),
                   n_action_steps=cfg.n_action_steps if n_action_steps is None else n_action_steps)
        self.num_steps = cfg.num_steps if num_steps is None else num_steps
        if self.num_steps < 1:
            raise UserError(f"num_steps must be at least 1, got {self.num_steps}")
        self.ivra = ivra
        self.ivra_layers: tuple[int, ...] = ()
        if ivra.enabled:
            try:
                self.ivra_layers = smolvla_ivra.resolve_layers(ivra, len(self.model.vlm_with_expert.text_model.layers))
            except ValueError as e:
                raise UserError(f"SmolVLA IVRA settings: {e}") from None

    @property
    def device(self) -> torch.device:
        return self.model.state_proj.weight.device

    # Inputs, as LeRobot's processors make them.

    def images(self, frames: Sequence[Frames]) -> list[torch.Tensor]:
        """One ``[B, 3, H, W]`` float32 tensor in [0, 1] per checkpoint camera, in its config order."""
        return [image_tensor(np.stack([np.asarray(f[cam], dtype=np.uint8) for f in frames])).to(self.device)
                for cam in self.views]

    def state(self, frames: Sequence[Frames]) -> torch.Tensor:
        """The normalised state, zero-padded to ``max_state_dim``: ``[B, 32]`` float32."""
        raw = libero_state(*(np.stack([np.asarray(f[k], dtype=np.float64) for f in frames]) for k in STATE_KEYS))
        state = self.loaded.processors.normalizer.normalize(STATE_KEY, raw)
        pad = self.model.config.max_state_dim - state.shape[-1]
        return torch.nn.functional.pad(state, (0, pad)).to(self.device)

    def tokens(self, instructions: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Token ids and the bool mask, as LeRobot's tokenizer step calls the tokenizer."""
        settings = self.loaded.processors.tokenizer
        out = self.loaded.tokenizer([prompt(i) for i in instructions], max_length=settings.max_length,
                                    truncation=settings.truncation, padding=settings.padding,
                                    padding_side=settings.padding_side, return_tensors="pt")
        return out["input_ids"].to(self.device), out["attention_mask"].to(dtype=torch.bool, device=self.device)

    # Chunks.

    @torch.inference_mode()
    def sample(self, frames: Sequence[Frames], instructions: Sequence[str], noise: torch.Tensor) -> np.ndarray:
        """One model call: ``[B, n_action_steps, 7]`` env actions, float64."""
        model = self.model
        tokens, mask = self.tokens(instructions)
        images, state = self.images(frames), self.state(frames)
        model_images, masks = model.prepare_images(images)
        embs, pad, att, features = model.embed_prefix(model_images, masks, tokens, mask, state)
        hook = None
        if self.ivra_layers:
            real = features[: len(images)]  # empty cameras are never mixed
            hook = smolvla_ivra.prefix_hook(self.ivra, self.ivra_layers, real, model.vlm_config.scale_factor,
                                            model.tokens_per_image)
        chunk = model.sample_from_prefix(embs, pad, att, noise.to(self.device), hook=hook, steps=self.num_steps)
        actions = chunk[:, : self.n_action_steps, : model.config.action_dim].to(torch.float32).cpu()
        actions = self.loaded.processors.unnormalizer.unnormalize(ACTION_KEY, actions)
        return actions.double().numpy()


def build_policy(preset: PolicyPreset, *, suite: Suite, checkpoint: Checkpoint, ivra: IVRAConfig,
                 device: torch.device) -> SmolVLAPolicy:
    """SmolVLA for a suite from a resolved checkpoint folder."""
    check_model_settings(preset, MODEL_SETTINGS, "SmolVLA")
    loaded = load_smolvla(checkpoint.folder, device=device)
    settings = _with_settings(preset, loaded.model.config)
    return SmolVLAPolicy(loaded, preset.protocol, numerics=preset.numerics, ivra=ivra,
                         n_action_steps=settings.n_action_steps, num_steps=settings.num_steps)


def _with_settings(preset: PolicyPreset, config):
    """The checkpoint's config with the preset's ``n_action_steps`` / ``num_steps``, checked as its own fields."""
    steps = {k: v for k, v in preset.model.items() if k in ("n_action_steps", "num_steps")}
    return config.with_settings(steps, f"model preset {preset.name!r}")


def check_policy(preset: PolicyPreset, *, suite: Suite, checkpoint: Checkpoint, ivra: IVRAConfig) -> None:
    """What ``build_policy`` refuses in the settings, the configs and IVRA against the VLM's layer count,
    read from the checkpoint's and the base VLM's config files (no weights)."""
    check_model_settings(preset, MODEL_SETTINGS, "SmolVLA")
    _with_settings(preset, policy_config(checkpoint.folder))
    if ivra.enabled:
        try:
            smolvla_ivra.resolve_layers(ivra, vlm_layer_count(checkpoint.folder))
        except ValueError as e:
            raise UserError(f"SmolVLA IVRA settings: {e}") from None
