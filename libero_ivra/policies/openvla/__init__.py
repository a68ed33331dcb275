"""OpenVLA-7B (LIBERO fine-tunes): our implementation loading the released checkpoints.

- ``OpenVLA``: the model (the shared Prismatic network, ``policies.prismatic``), batched greedy
  decoding; ``load_openvla`` loads it from a folder or hub id.
- ``OpenVLAPolicy`` / ``build_policy``: the LIBERO policy (observation pipeline, gripper, IVRA).
- ``make_tiny_checkpoint``: a small random checkpoint in the official layout.

The processor (prompt, tokenizer, image normalization) and the LIBERO image pipeline are
Prismatic's, shared with OpenVLA-OFT: ``policies.prismatic.processing`` and ``.observation``.
"""

from libero_ivra.policies.openvla.loading import HUB_PATTERNS, load_openvla
from libero_ivra.policies.openvla.modeling import OpenVLA
from libero_ivra.policies.openvla.policy import OpenVLAPolicy, build_policy, check_policy
from libero_ivra.policies.openvla.tiny import make_tiny_checkpoint

__all__ = ["HUB_PATTERNS", "OpenVLA", "OpenVLAPolicy", "build_policy", "check_policy", "load_openvla", "make_tiny_checkpoint"]
