"""The released SmolVLA layouts at their real shapes, for parameter counts and the GPU check.

The base VLM ``HuggingFaceTB/SmolVLM2-500M-Video-Instruct`` (SigLIP-B/16 at 512 px, 768 wide, 12
layers; SmolLM2-360M, 960 wide, 32 layers, 15 heads / 5 KV heads of 64, vocab 49280) as
reference/smolvla.md and the fixture README give it; its config cannot be fetched here, so these
are the sizes the reference's meta-device count (450,046,176 with the unused ``lm_head``) confirms.
"""

from __future__ import annotations

import copy
from dataclasses import replace

from libero_ivra.policies.smolvla.config import SmolVLAConfig

IMAGE_KEYS = ("observation.images.image", "observation.images.image2")
#: LeRobot's ``SmolVLAConfig()`` defaults (``lerobot/smolvla_base``; reportedly ``lerobot/smolvla_libero``).
BASE = SmolVLAConfig(image_keys=IMAGE_KEYS, state_dim=8, action_dim=7)
#: Reportedly ``HuggingFaceVLA/smolvla_libero`` (third-party notes): 32 VLM layers, expert width 0.5, n_action_steps 1.
HUGGINGFACEVLA_LIBERO = replace(BASE, num_vlm_layers=32, expert_width_multiplier=0.5, n_action_steps=1)


def smolvlm2_500m_config():
    """A ``SmolVLMConfig`` at SmolVLM2-500M's sizes."""
    from transformers import SmolVLMConfig

    config = SmolVLMConfig(
        scale_factor=4, image_token_id=49190, pad_token_id=2, tie_word_embeddings=False,
        vision_config={"hidden_size": 768, "intermediate_size": 3072, "num_hidden_layers": 12, "num_attention_heads": 12,
                       "image_size": 512, "patch_size": 16, "hidden_act": "gelu_pytorch_tanh", "layer_norm_eps": 1e-6},
        text_config={"model_type": "llama", "hidden_size": 960, "intermediate_size": 2560, "num_hidden_layers": 32,
                     "num_attention_heads": 15, "num_key_value_heads": 5, "head_dim": 64, "vocab_size": 49280,
                     "rms_norm_eps": 1e-5, "rope_theta": 100000.0, "max_position_embeddings": 8192, "pad_token_id": 2},
    )
    config.vision_config._attn_implementation = "sdpa"
    config.text_config._attn_implementation = "eager"
    return config


def vlm_config_for(cfg: SmolVLAConfig):
    config = copy.deepcopy(smolvlm2_500m_config())
    config.text_config.num_hidden_layers = cfg.num_vlm_layers
    return config


def parameter_count(cfg: SmolVLAConfig) -> dict[str, int]:
    """Parameters of a layout counted on the meta device: the model built here, and with LeRobot's unused
    ``lm_head`` (hidden x vocab) as LeRobot's own count includes it."""
    from libero_ivra.policies.smolvla.loading import build_on_meta

    vlm = vlm_config_for(cfg)
    model = build_on_meta(cfg, vlm)
    built = sum(p.numel() for p in model.parameters())
    return {"built": built, "with_lm_head": built + vlm.text_config.hidden_size * vlm.text_config.vocab_size}
