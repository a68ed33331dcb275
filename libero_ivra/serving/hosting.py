"""A policy server for a run spec's policy: the policy built once, its metadata, its observation.

The metadata states what answers (reference/serving.md: openpi sends ``policy.metadata``, ``{}``
for ``pi05_libero``; ours says more): the protocol and request forms, the kind and preset, the
model settings, the checkpoint's content fingerprint, whether IVRA can be applied (per request),
the observation the policy reads, and the batching settings.
"""

from __future__ import annotations

from dataclasses import replace
from importlib import metadata as dist

from libero_ivra.kinds import takes_ivra
from libero_ivra.options import ExecutionOptions
from libero_ivra.policies import build_policy, policy_class
from libero_ivra.presets import IVRAConfig
from libero_ivra.run.runner import checkpoint_content
from libero_ivra.serving.protocol import FORM, FORM_KEY, PROTOCOL, Observation
from libero_ivra.serving.server import Engine, PolicyServer
from libero_ivra.spec import RunSpec


def applies_ivra(kind: str) -> bool:
    """Whether a kind's policy can apply IVRA (an import-path class says so by its ``applies_ivra``)."""
    known = takes_ivra(kind)
    return known if known is not None else bool(getattr(policy_class(kind), "applies_ivra", False))


def policy_server(spec: RunSpec, options: ExecutionOptions | None = None, *, host: str = "127.0.0.1",
                  port: int = 8000, api_key: str | None = None, batch_size: int = 1,
                  max_wait_ms: float = 0.0) -> PolicyServer:
    """A server of ``spec``'s policy (loaded now, so a bad checkpoint fails before anything listens)."""
    options = options or ExecutionOptions()
    protocol = spec.preset.protocol
    observation = Observation(tuple(protocol.cameras), protocol.image_size, tuple(protocol.state))
    applies = applies_ivra(spec.preset.kind)
    default = spec.ivra if spec.ivra.enabled else IVRAConfig()
    engine = Engine(lambda ivra: build_policy(replace(spec, ivra=ivra), options), default, applies)
    info = {
        "protocol": PROTOCOL,
        "server": f"libero-ivra {dist.version('libero-ivra')}",
        "forms": [f"{FORM_KEY}/{FORM}", "openpi-libero"],
        "kind": spec.preset.kind,
        "model": spec.preset.name,
        "model_settings": dict(spec.preset.model),
        "checkpoint": checkpoint_content(spec),
        "ivra": {"applies": applies, "per_request": True},
        "ivra_default": default.to_dict() if default.enabled else {"enabled": False},
        "observation": observation.to_dict(),
        "action_dim": 7,
    }
    server = PolicyServer(engine, info, observation, host=host, port=port, api_key=api_key,
                          batch_size=batch_size, max_wait_ms=max_wait_ms)
    engine.adopt(default, build_policy(replace(spec, ivra=default), options))
    return server
