"""SmolVLA's settings: the policy's ``config.json`` (LeRobot's ``SmolVLAConfig``) and the base VLM's
``SmolVLMConfig``, as inference reads them.

Defaults are ``lerobot@v0.4.4:src/lerobot/policies/smolvla/configuration_smolvla.py:31-110``; a
``config.json`` written by LeRobot states every field. The fields LeRobot's VLA configs share,
and their reading, are ``policies.lerobot.config``. What inference cannot honour is refused
with one line (``prefix_length`` > 0, ``add_image_special_tokens``, an unknown attention mode),
never ignored.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from libero_ivra.errors import UserError
from libero_ivra.policies.lerobot.config import MAX_COUNT, LeRobotConfig, limited

POLICY_TYPE = "smolvla"
#: LeRobot's LIBERO camera mapping (``envs/libero.py:138-143``): robosuite camera -> policy image key.
CAMERA_KEYS = {"agentview": "observation.images.image", "robot0_eye_in_hand": "observation.images.image2"}


def get_intermediate_size(hidden_dim: int, ffn_dim_multiplier: int = 4, multiple_of: int = 256) -> int:
    """The expert's MLP width (smolvlm_with_expert.py:54-58)."""
    hidden_dim = int(2 * hidden_dim / 3)
    hidden_dim = int(ffn_dim_multiplier * hidden_dim)
    return multiple_of * ((hidden_dim + multiple_of - 1) // multiple_of)


@dataclass(frozen=True, kw_only=True)
class SmolVLAConfig(LeRobotConfig):
    """The fields of LeRobot's ``SmolVLAConfig`` that inference reads, beyond the common ones."""

    resize_imgs_with_padding: tuple[int, int] | None = limited((512, 512), at_least=1, at_most=MAX_COUNT)
    num_steps: int = limited(10, at_least=1, at_most=MAX_COUNT)
    use_cache: bool = True
    vlm_model_name: str = "HuggingFaceTB/SmolVLM2-500M-Video-Instruct"
    attention_mode: str = "cross_attn"
    prefix_length: int = -1
    num_expert_layers: int = -1
    num_vlm_layers: int = 16
    self_attn_every_n_layers: int = 2
    expert_width_multiplier: float = limited(0.75, above=0, at_most=MAX_COUNT)
    add_image_special_tokens: bool = False

    def problems(self) -> list[str]:
        problems = super().problems()
        if self.prefix_length > 0:
            problems.append(f"prefix_length {self.prefix_length} (prefix padding) is not implemented")
        if self.add_image_special_tokens:
            problems.append("add_image_special_tokens = true is not implemented")
        if self.attention_mode not in ("cross_attn", "self_attn"):
            problems.append(f"attention_mode {self.attention_mode!r} is unknown")
        return problems

    def is_cross_attention_layer(self, layer: int) -> bool:
        """Odd layers (``self_attn_every_n_layers`` 2) attend to the prefix only (smolvlm_with_expert.py:474-483)."""
        every = self.self_attn_every_n_layers
        return "cross" in self.attention_mode and not (every > 0 and layer % every == 0)




def base_config(folder: Path, cfg: SmolVLAConfig):
    """The base VLM's ``SmolVLMConfig`` with the text model truncated to ``num_vlm_layers``."""
    from transformers import AutoConfig, SmolVLMConfig

    try:
        config = AutoConfig.from_pretrained(str(folder))
    except (OSError, ValueError) as e:
        raise UserError(f"base VLM config {folder / 'config.json'} cannot be read: {str(e).splitlines()[0]}") from None
    if not isinstance(config, SmolVLMConfig):
        raise UserError(f"base VLM {folder} is a {type(config).__name__}, SmolVLA needs a SmolVLMConfig")
    text = config.text_config
    if cfg.num_vlm_layers > 0:
        if cfg.num_vlm_layers > text.num_hidden_layers:
            raise UserError(f"num_vlm_layers {cfg.num_vlm_layers} exceeds the base VLM's {text.num_hidden_layers} layers")
        text.num_hidden_layers = cfg.num_vlm_layers
    if cfg.num_expert_layers > 0 and text.num_hidden_layers % cfg.num_expert_layers:
        raise UserError(f"num_vlm_layers {text.num_hidden_layers} is no multiple of num_expert_layers {cfg.num_expert_layers}")
    config.vision_config._attn_implementation = "sdpa"  # as observed in the reference (fixture README)
    text._attn_implementation = "eager"  # never used: SmolVLA calls the layers' pieces itself
    return config
