"""X-VLA (Zheng et al., ICLR 2026) on transformers' native Florence-2, as LeRobot's ``xvla`` policy
runs it on LIBERO, with IVRA.

``XVLA`` is the model, ``load_xvla`` builds it from a LeRobot checkpoint (folder or hub id),
``XVLAPolicy`` serves LIBERO env slots, ``build_policy`` is the entry point that
``libero_ivra.policies.build_policy`` calls, and ``make_tiny_checkpoint`` writes a tiny random
checkpoint in LeRobot's layout.
"""

from libero_ivra.policies.xvla.loading import load_xvla, loaded_sources
from libero_ivra.policies.xvla.modeling import XVLA
from libero_ivra.policies.xvla.policy import XVLAPolicy, build_policy, check_policy
from libero_ivra.policies.xvla.tiny import make_tiny_checkpoint

__all__ = ["XVLA", "XVLAPolicy", "build_policy", "check_policy", "load_xvla", "make_tiny_checkpoint"]
