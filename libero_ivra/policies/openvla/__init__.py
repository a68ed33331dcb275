"""OpenVLA-7B (LIBERO fine-tunes): our implementation loading the released checkpoints.

- ``OpenVLA``: the model (timm ViTs + transformers Llama), batched greedy decoding.
- ``OpenVLAProcessor``: prompt, tokenizer and per-backbone image normalization (``processing``);
  ``observation``: the LIBERO image pipeline before it (JPEG round trip, Lanczos resize, crop).
- ``OpenVLAPolicy`` / ``build_policy``: the LIBERO policy (observation pipeline, gripper, IVRA).
- ``make_tiny_checkpoint``: a small random checkpoint in the official layout.
"""

from libero_ivra.policies.openvla.loading import HUB_PATTERNS
from libero_ivra.policies.openvla.modeling import OpenVLA
from libero_ivra.policies.openvla.policy import OpenVLAPolicy, build_policy
from libero_ivra.policies.openvla.processing import OpenVLAProcessor
from libero_ivra.policies.openvla.tiny import make_tiny_checkpoint

__all__ = ["HUB_PATTERNS", "OpenVLA", "OpenVLAPolicy", "OpenVLAProcessor", "build_policy", "make_tiny_checkpoint"]
