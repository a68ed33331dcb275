"""libero-ivra: LIBERO benchmark runs of VLA policies with and without IVRA.

The Python entry points (imported lazily, so ``import libero_ivra`` stays light)::

    from libero_ivra import build_spec, execute, ExecutionOptions
    spec = build_spec(suite="goal", model="openvla", ivra=True, checkpoint="/models/openvla-goal")
    run_name, plan = execute(spec, Path("runs"), ExecutionOptions(workers=2))

    from libero_ivra import Store, compare, write_comparison
    with Store.open(Path("runs") / STORE_NAME) as store:
        comparison = compare(store, [(run_a, run_b)])

``build_policy(spec, options)`` builds a policy on its own (e.g. to call ``act`` directly).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "build_spec": "libero_ivra.spec",
    "RunSpec": "libero_ivra.spec",
    "EpisodeKey": "libero_ivra.spec",
    "ExecutionOptions": "libero_ivra.options",
    "execute": "libero_ivra.run.runner",
    "build_policy": "libero_ivra.policies",
    "Store": "libero_ivra.store",
    "STORE_NAME": "libero_ivra.store",
    "compare": "libero_ivra.report.compare",
    "compare_runs": "libero_ivra.report.compare",
    "write_comparison": "libero_ivra.report.writer",
    "UserError": "libero_ivra.errors",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'libero_ivra' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
