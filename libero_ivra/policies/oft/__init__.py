"""OpenVLA-OFT (Kim et al. 2025; moojink/openvla-oft LIBERO fine-tunes): our implementation loading
the released checkpoints, on the Prismatic network it shares with OpenVLA (``policies.prismatic``).

- ``OpenVLAOFT``: the model: two images, the proprio token, 56 zero placeholders and the stop
  token, one bidirectional LLM forward, the L1 head; ``load_oft`` builds it from a folder.
- ``OFTPolicy`` / ``build_policy``: the LIBERO policy (two cameras, proprio, 8-action chunks
  executed open loop, gripper post-processing, IVRA per camera view).
- ``make_tiny_checkpoint``: a small random checkpoint in the released layout.
"""

from libero_ivra.policies.oft.loading import HUB_PATTERNS, load_oft
from libero_ivra.policies.oft.modeling import OpenVLAOFT
from libero_ivra.policies.oft.policy import OFTPolicy, build_policy, check_policy
from libero_ivra.policies.oft.tiny import make_tiny_checkpoint

__all__ = ["HUB_PATTERNS", "OFTPolicy", "OpenVLAOFT", "build_policy", "check_policy", "load_oft", "make_tiny_checkpoint"]
