"""FLOWER VLA (Reuss et al., CoRL 2025) on transformers' native Florence-2, with IVRA.

``FLOWER`` is the model, ``load_flower`` builds it from a released checkpoint (folder or hub
id), ``FLOWERPolicy`` serves LIBERO env slots, ``build_policy`` is the entry point that
``libero_ivra.policies.build_policy`` calls, and ``make_tiny_checkpoint`` writes a tiny random
checkpoint in the released layout.
"""

from libero_ivra.policies.flower.config import FlowerConfig
from libero_ivra.policies.flower.loading import HUB_PATTERNS, load_flower, load_tokenizer
from libero_ivra.policies.flower.modeling import FLOWER, visual_patch_starts
from libero_ivra.policies.flower.policy import FLOWERPolicy, build_policy, check_policy
from libero_ivra.policies.flower.tiny import make_tiny_checkpoint

__all__ = [
    "HUB_PATTERNS",
    "FLOWER",
    "FLOWERPolicy",
    "FlowerConfig",
    "build_policy", "check_policy",
    "load_flower",
    "load_tokenizer",
    "make_tiny_checkpoint",
    "visual_patch_starts",
]
