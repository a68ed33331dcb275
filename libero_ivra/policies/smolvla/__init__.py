"""SmolVLA (LeRobot's own VLA) on transformers' native SmolVLM classes, with IVRA, on the LeRobot core.

``SmolVLA`` is the model (``modeling``), ``load_smolvla`` builds it from a released LeRobot
checkpoint, ``SmolVLAPolicy`` serves LIBERO env slots on LeRobot's protocol, ``build_policy`` is the
entry point ``libero_ivra.policies.build_policy`` calls, and ``make_tiny_checkpoint`` writes a tiny
random checkpoint in the released layout.
"""

from libero_ivra.policies.smolvla.config import SmolVLAConfig
from libero_ivra.policies.smolvla.loading import load_smolvla, loaded_sources
from libero_ivra.policies.smolvla.modeling import SmolVLA
from libero_ivra.policies.smolvla.policy import SmolVLAPolicy, build_policy, check_policy
from libero_ivra.policies.smolvla.tiny import make_tiny_checkpoint

__all__ = ["SmolVLA", "SmolVLAConfig", "SmolVLAPolicy", "build_policy", "check_policy", "load_smolvla",
           "loaded_sources", "make_tiny_checkpoint"]
