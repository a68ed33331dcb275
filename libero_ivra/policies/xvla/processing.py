"""X-VLA's LIBERO observation, exactly as ``lerobot-eval`` builds it for an X-VLA policy.

Env side (``processor_xvla.py:131-217, :367-411``; xvla.md 3): frames uint8 -> float32 / 255
(``preprocess_observation``); **only the agent view** (``observation.images.image``) turned 180
degrees, the wrist view as rendered; every view ImageNet-normalised; the 20-D state
``[eef_pos, R[:, 0], R[:, 1], 0, zeros(10)]`` from the controller's grip-site matrix
``ee_ori_mat`` (not the quaternion), cast once to float32. Policy side (the checkpoint's
``policy_preprocessor.json``): the task tokenised to 64 with right padding (all 64 attended, the
mask is never used), the domain id, the normaliser (IDENTITY in LeRobot's default). Model side
(``_prepare_images``): optional ``resize_with_pad`` (pad 0 after the normalisation), missing views
up to ``num_image_views`` as zero images with mask False.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from libero_ivra.errors import UserError
from libero_ivra.frames import Frames
from libero_ivra.policies.lerobot import Processors, flip_180, image_tensor, resize_with_pad
from libero_ivra.policies.lerobot.checkpoint import read_json
from libero_ivra.policies.lerobot.processors import PREPROCESSOR
from libero_ivra.policies.xvla.config import AGENT_VIEW_KEY, STATE_KEY, XVLAConfig

log = logging.getLogger(__name__)

#: ``datasets/factory.py:32-35``.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
#: LeRobot's LIBERO cameras (``envs/libero.py:138-143``) by their policy feature keys.
CAMERA_KEYS = {"observation.images.image": "agentview", "observation.images.image2": "robot0_eye_in_hand"}
#: The robot state X-VLA reads: ``robot_state.eef.pos`` and ``.mat`` (``envs/libero.py:251-277``).
STATE_KEYS = ("robot0_eef_pos", "controller_ee_ori_mat")
DOMAIN_STEP = "xvla_add_domain_id"
#: ``XVLAAddDomainIdProcessorStep.domain_id``'s code default (processor_xvla.py:426-436): what the
#: model gets when the policy preprocessor has no domain step (the env-side step has no effect).
DEFAULT_DOMAIN_ID = 0


def imagenet_normalize(images: torch.Tensor) -> torch.Tensor:
    """``(x - mean) / std`` per channel of ``[B, 3, H, W]`` images in [0, 1]."""
    if float(images.min()) < 0.0 or float(images.max()) > 1.0:
        raise ValueError("ImageNet normalisation expects images in [0, 1]")
    mean = torch.tensor(IMAGENET_MEAN, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
    return (images - mean) / std


def view_images(frames: np.ndarray, key: str) -> torch.Tensor:
    """``[B, H, W, 3]`` uint8 renders of the camera behind ``key`` -> ``[B, 3, H, W]`` normalised float32."""
    x = image_tensor(frames)
    return imagenet_normalize(flip_180(x) if key == AGENT_VIEW_KEY else x)


def libero_state(eef_pos: np.ndarray, ee_ori_mat: np.ndarray) -> torch.Tensor:
    """``[B, 3]`` positions and ``[B, 3, 3]`` controller matrices (float64) -> the ``[B, 20]`` float32 state."""
    pos = torch.from_numpy(np.asarray(eef_pos, dtype=np.float64))
    mat = torch.from_numpy(np.asarray(ee_ori_mat, dtype=np.float64)).reshape(-1, 3, 3)
    b = pos.shape[0]
    state = torch.cat([pos, mat[:, :3, 0], mat[:, :3, 1], torch.zeros(b, 1, dtype=torch.float64)], dim=-1)
    return torch.cat([state.to(torch.float32), torch.zeros(b, 10, dtype=torch.float32)], dim=-1)


def domain_id(folder: Path) -> int:
    """The domain id the policy preprocessor sets; without a domain step, LeRobot's code default 0."""
    steps = read_json(folder / PREPROCESSOR, f"LeRobot checkpoint {folder}").get("steps", [])
    found = [s for s in steps if isinstance(s, dict) and s.get("registry_name") == DOMAIN_STEP]
    if not found:
        log.warning("X-VLA checkpoint %s: %s has no %s step; the model gets domain %d, as lerobot-eval gives it "
                    "(LIBERO's domain in xvla-base is 3)", folder, PREPROCESSOR, DOMAIN_STEP, DEFAULT_DOMAIN_ID)
        return DEFAULT_DOMAIN_ID
    value = found[-1].get("config", {}).get("domain_id", DEFAULT_DOMAIN_ID)
    if isinstance(value, bool) or not isinstance(value, int):
        raise UserError(f"{folder / PREPROCESSOR}: {DOMAIN_STEP} domain_id must be an integer, got {value!r}")
    return value


@dataclass
class Inputs:
    """One batch as the model takes it."""

    pixel_values: torch.Tensor  # [B, V, 3, H, W]
    image_mask: torch.Tensor  # [B, V] bool
    input_ids: torch.Tensor  # [B, 64]
    proprio: torch.Tensor  # [B, max_state_dim]
    domain_id: torch.Tensor  # [B]


class XVLAProcessor:
    """Frames, state and instructions of a batch -> ``Inputs`` (and chunks back to the action space)."""

    def __init__(self, config: XVLAConfig, processors: Processors, tokenizer, domain: int) -> None:
        # The state is the env processor's 20-D one whatever width config.json states: LeRobot pads it to
        # max_state_dim (pad_vector, truncate=True) without reading the feature's shape.
        if domain < 0 or domain >= config.num_domains:
            raise UserError(f"X-VLA checkpoint: domain id {domain} outside the model's {config.num_domains} domains")
        unknown = [k for k in config.image_keys if k not in CAMERA_KEYS]
        if unknown:
            raise UserError(f"X-VLA checkpoint image input {unknown[0]!r} is none of LeRobot's LIBERO cameras "
                            f"({', '.join(CAMERA_KEYS)})")
        if processors.tokenizer is None:
            raise UserError("X-VLA checkpoint: policy_preprocessor.json has no tokenizer_processor step")
        self.config, self.processors, self.tokenizer, self.domain = config, processors, tokenizer, domain
        self.cameras = tuple(CAMERA_KEYS[k] for k in config.image_keys)

    def tokens(self, instructions: Sequence[str]) -> torch.Tensor:
        """Token ids as the tokenizer step makes them (``task.language``, nothing appended)."""
        s = self.processors.tokenizer
        out = self.tokenizer(list(instructions), max_length=s.max_length, truncation=s.truncation, padding=s.padding,
                             padding_side=s.padding_side, return_tensors="pt")
        return out["input_ids"]

    def images(self, frames: Sequence[Frames]) -> tuple[torch.Tensor, torch.Tensor]:
        """``[B, V, 3, H, W]`` normalised views (empty views zero) and their ``[B, V]`` validity."""
        cfg = self.config
        views = []
        for key, cam in zip(cfg.image_keys, self.cameras):
            img = view_images(np.stack([np.asarray(f[cam], dtype=np.uint8) for f in frames]), key)
            img = self.processors.normalizer.normalize(key, img)
            if cfg.resize_imgs_with_padding is not None:
                img = resize_with_pad(img, *cfg.resize_imgs_with_padding, pad_value=0.0)
            views.append(img)
        stacked = torch.stack(views, dim=1)
        mask = torch.ones(stacked.shape[:2], dtype=torch.bool)
        pad = cfg.total_views - stacked.shape[1]
        if pad > 0:
            stacked = torch.cat([stacked, stacked.new_zeros((stacked.shape[0], pad, *stacked.shape[2:]))], dim=1)
            mask = torch.cat([mask, torch.zeros(mask.shape[0], pad, dtype=torch.bool)], dim=1)
        return stacked, mask

    def state(self, frames: Sequence[Frames]) -> torch.Tensor:
        """The normalised 20-D state, zero-padded (or cut) to ``max_state_dim`` (``pad_vector(truncate=True)``)."""
        raw = libero_state(*(np.stack([np.asarray(f[k], dtype=np.float64) for f in frames]) for k in STATE_KEYS))
        state = self.processors.normalizer.normalize(STATE_KEY, raw)
        return torch.nn.functional.pad(state, (0, self.config.proprio_dim - state.shape[-1]))

    def __call__(self, frames: Sequence[Frames], instructions: Sequence[str]) -> Inputs:
        images, mask = self.images(frames)
        return Inputs(images, mask, self.tokens(instructions), self.state(frames),
                      torch.full((len(frames),), self.domain, dtype=torch.long))
