"""π0.5's inputs and outputs on the LeRobot LIBERO path, on the shared LeRobot core.

Frames arrive already turned 180° (the LeRobot protocol's ``rotate_180``; ``observation.flip_180``
is that step). Per step (``lerobot_eval.py:162-189``, ``processor_pi05.py:133-158``,
``modeling_pi05.py:1143-1193``):

- images: uint8 -> float32 / 255; ``resize_with_pad(224, 224, pad -1)``, centred, only when the size is not
  224 (pads become -3 after the scaling), then ``2x - 1``. Slots in ``config.json`` order, present
  cameras first, then ``empty_cameras`` slots of -1 with mask False;
- state: the 8-D LIBERO state (float32), normalised in float32 with the checkpoint's mode
  (``normalization_mapping``, read from the preprocessor's normaliser step, not assumed), binned
  and written into the prompt (``prompt``), tokenised (``tokenizer``);
- actions: the first ``action_dim`` of the 32 padded dims, unnormalised (postprocessor).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from libero_ivra.policies.lerobot.config import ACTION_KEY, STATE_KEY
from libero_ivra.policies.lerobot.images import resize_with_pad
from libero_ivra.policies.lerobot.observation import image_tensor
from libero_ivra.policies.lerobot.processors import Processors
from libero_ivra.policies.pi05.config import Pi05Config
from libero_ivra.policies.pi05.prompt import build_prompt, state_bins
from libero_ivra.policies.pi05.tokenizer import PromptTokenizer


@dataclass
class ModelInputs:
    images: torch.Tensor  # [B, S, 3, 224, 224] float32
    image_masks: torch.Tensor  # [B, S] bool
    tokens: torch.Tensor  # [B, 200] int64
    token_mask: torch.Tensor  # [B, 200] bool
    prompts: list[str]
    state_norm: torch.Tensor  # [B, state_dim] float32


class Pi05Processor:
    def __init__(self, config: Pi05Config, processors: Processors, tokenizer: PromptTokenizer):
        self.config = config
        self.processors = processors
        self.tokenizer = tokenizer

    def images(self, frames: Mapping[str, np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
        """Turned uint8 frames ``{key: [B, H, W, 3]}`` by LeRobot key -> slots and their masks."""
        size = self.config.image_resolution
        slots = []
        for key in self.config.image_keys:
            img = image_tensor(frames[key])
            if tuple(img.shape[-2:]) != tuple(size):
                # π0.5 centres the image (modeling_pi05.py resize_with_pad_torch); SmolVLA pads top-left
                img = resize_with_pad(img, size[1], size[0], pad_value=-1.0, placement="centre")
            slots.append(img * 2.0 - 1.0)
        b = slots[0].shape[0]
        masks = [True] * len(slots)
        for _ in range(self.config.empty_cameras):
            slots.append(torch.full_like(slots[0], -1.0))
            masks.append(False)
        return torch.stack(slots, dim=1), torch.tensor(masks).expand(b, -1).clone()

    def prompts(self, state: torch.Tensor, tasks: Sequence[str]) -> tuple[list[str], torch.Tensor]:
        """The float32 LIBERO state ``[B, 8]`` and task strings -> prompts and the normalised state."""
        state_norm = self.processors.normalizer.normalize(STATE_KEY, state.to(torch.float32))
        bins = state_bins(state_norm.numpy())
        return [build_prompt(task, b) for task, b in zip(tasks, bins, strict=True)], state_norm

    def inputs(self, frames: Mapping[str, np.ndarray], state: torch.Tensor, tasks: Sequence[str]) -> ModelInputs:
        images, masks = self.images(frames)
        prompts, state_norm = self.prompts(state, tasks)
        ids, mask = self.tokenizer(prompts)
        return ModelInputs(images, masks, torch.from_numpy(ids), torch.from_numpy(mask), prompts, state_norm)

    def actions(self, chunk: torch.Tensor) -> torch.Tensor:
        """Padded normalised chunk ``[B, 50, 32]`` -> env actions ``[B, 50, action_dim]`` float32."""
        return self.processors.unnormalizer.unnormalize(ACTION_KEY, chunk[..., : self.config.action_dim].float())
