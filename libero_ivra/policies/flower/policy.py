"""FLOWER as a LIBERO policy: batched chunk prediction with per-slot seeded noise.

LIBERO protocol (flower.md 3): both cameras at 224 without rotation; each 10-action chunk is
executed open-loop and the model re-plans every 10 steps per slot (``ChunkingPolicy`` keeps the
per-slot queues); actions go to the env unchanged, clamped to [-1, 1] by the sampler.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tokenizers import Tokenizer

from libero_ivra.errors import UserError
from libero_ivra.presets import IVRAConfig, PolicyPreset, Protocol, Suite
from libero_ivra.policies.base import ChunkingPolicy, Frames
from libero_ivra import hub
from libero_ivra.hub import Checkpoint
from libero_ivra.policies.flower.config import PROMPT_TEMPLATE
from libero_ivra.policies.flower.loading import load_flower, load_tokenizer
from libero_ivra.policies.flower.modeling import FLOWER
from libero_ivra.spec import FLOW_EMBEDDING_SETTING, FLOW_EMBEDDING_STAND_IN


def policy_prompt(instruction: str) -> str:
    """The text FLOWER encodes for a LIBERO instruction (flower.md 1.2)."""
    return PROMPT_TEMPLATE.format(instruction=instruction)


class FLOWERPolicy(ChunkingPolicy):
    """Serves a batch of env slots with one FLOWER model.

    The initial noise of each chunk comes from the slot's own CPU ``torch.Generator``, seeded
    from the episode seed at ``reset``, so paired runs (IVRA off and on) share their noise.
    numerics ``fast``: all slots that need a chunk share one vision pass, one encoder pass and
    one batched sampling loop over right-padded prompts; padding changes the shapes of the
    matrix products, so a slot's actions depend on its batch in the last bits (measured on
    CPU), and the simulator carries such differences on. ``strict``: each slot gets a forward
    of its own, as in the reference's one-episode-at-a-time evaluation, so its actions are
    bit-identical whatever else is in the batch.
    """

    def __init__(
        self,
        model: FLOWER,
        tokenizer: Tokenizer,
        protocol: Protocol,
        *,
        chunk: int = 10,
        sampling_steps: int = 4,
        numerics: str,
    ) -> None:
        super().__init__()
        cfg = model.config
        if len(protocol.cameras) < cfg.num_views:
            raise UserError(f"FLOWER needs {cfg.num_views} cameras, the preset renders {len(protocol.cameras)}")
        if not 1 <= chunk <= cfg.act_window_size:
            raise UserError(f"FLOWER chunk must lie in 1..{cfg.act_window_size}, got {chunk}")
        self.model = model
        self.tokenizer = tokenizer
        self.cameras = tuple(protocol.cameras)
        self.image_size = protocol.image_size
        self.chunk = chunk
        self.sampling_steps = sampling_steps
        self.numerics = numerics
        pad = tokenizer.token_to_id("<pad>")
        self._pad_id = 1 if pad is None else pad
        self._generators: dict[int, torch.Generator] = {}

    @property
    def device(self) -> torch.device:
        return self.model.flow_embedding.device

    def reset_slot(self, slot: int, seed: int) -> None:
        self._generators[slot] = torch.Generator(device="cpu").manual_seed(int(seed))

    def noise(self, slots: Sequence[int]) -> torch.Tensor:
        """The next initial noise ``[len(slots), T, 7]``, one draw from each slot's generator."""
        cfg = self.model.config
        shape = (cfg.act_window_size, cfg.action_dim)
        return torch.stack([torch.randn(shape, generator=self._generators[s]) for s in slots])

    def tokenize(self, instructions: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Right-padded prompt ids ``[B, L]`` and their mask (True = real token)."""
        encodings = self.tokenizer.encode_batch([policy_prompt(i) for i in instructions])
        length = max(len(e.ids) for e in encodings)
        ids = torch.full((len(encodings), length), self._pad_id, dtype=torch.long)
        mask = torch.zeros((len(encodings), length), dtype=torch.bool)
        for row, e in enumerate(encodings):
            ids[row, : len(e.ids)] = torch.tensor(e.ids, dtype=torch.long)
            mask[row, : len(e.ids)] = True
        return ids, mask

    def images(self, frames: Sequence[Frames]) -> torch.Tensor:
        """``[B, V, H, W, 3]`` uint8, static camera first (``rgb_static``, then ``rgb_gripper``)."""
        views = self.cameras[: self.model.config.num_views]
        return torch.from_numpy(np.stack([np.stack([np.asarray(f[c], dtype=np.uint8) for c in views]) for f in frames]))

    @torch.no_grad()
    def predict_chunks(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        missing = [s for s in slots if s not in self._generators]
        if missing:
            raise RuntimeError(f"FLOWER slots {missing} were never reset")
        noise = self.noise(slots)
        if self.numerics == "strict":
            return np.concatenate([self._sample(frames[b : b + 1], instructions[b : b + 1], noise[b : b + 1])
                                   for b in range(len(slots))])
        return self._sample(frames, instructions, noise)

    def _sample(self, frames: Sequence[Frames], instructions: Sequence[str], noise: torch.Tensor) -> np.ndarray:
        """One model call on a batch: ``[B, chunk, 7]`` float64."""
        device = self.device
        pixels = self.model.preprocess(self.images(frames).to(device))
        ids, mask = self.tokenize(instructions)
        actions = self.model(pixels, ids.to(device), noise.to(device), mask.to(device), steps=self.sampling_steps)
        return actions[:, : self.chunk].double().cpu().numpy()

    def close(self) -> None:
        self.model.configure_ivra(IVRAConfig())
        self._generators.clear()


#: Model settings of the preset (``[model]``) this package reads.
_MODEL_SETTINGS = ("sampling_steps", "chunk", "numerics", "flow_embedding_source")


def flow_table(source: str) -> Path | None:
    """The base Florence-2 weights file for ``<Flow>``, or None for the stand-in.

    ``source`` is what the spec located (``spec.resolve_flow_embedding_source``) and hashed, so
    it is looked up as is: a table that is no longer there is an error, never a silent stand-in
    that the run's record would not name.
    """
    if source == FLOW_EMBEDDING_STAND_IN:
        return None
    try:
        return hub.locate_weights(source).path
    except hub.Unavailable as e:
        raise UserError(f"<Flow> embedding source {source}: {e}") from None


def check_policy(preset: PolicyPreset, *, suite: Suite, checkpoint: Checkpoint, ivra: IVRAConfig) -> None:
    """What ``build_policy`` refuses before it reads weights: unknown settings. FLOWER's encoder depth is
    read from its weights, so its IVRA settings are checked when the policy is built."""
    unknown = sorted(set(preset.model) - set(_MODEL_SETTINGS))
    if unknown:
        raise UserError(f"model preset {preset.name!r}: unknown FLOWER settings {', '.join(unknown)}")


def build_policy(
    preset: PolicyPreset, *, suite: Suite, checkpoint: Checkpoint, ivra: IVRAConfig, device: torch.device
) -> FLOWERPolicy:
    """FLOWER for a suite from a resolved checkpoint folder."""
    check_policy(preset, suite=suite, checkpoint=checkpoint, ivra=ivra)
    table = flow_table(str(preset.model.get(FLOW_EMBEDDING_SETTING, FLOW_EMBEDDING_STAND_IN)))
    model, report = load_flower(checkpoint.folder, device=device, flow_table=table)
    try:
        model.configure_ivra(ivra)
    except ValueError as e:
        raise UserError(f"FLOWER IVRA settings: {e}") from None
    return FLOWERPolicy(
        model,
        load_tokenizer(report.folder),
        preset.protocol,
        chunk=int(preset.model.get("chunk", model.config.act_window_size)),
        sampling_steps=int(preset.model.get("sampling_steps", model.config.sampling_steps)),
        numerics=preset.numerics,
    )
