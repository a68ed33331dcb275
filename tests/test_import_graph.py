"""The store, spec, presets, simulator and report layers never import torch.

Simulator workers, the store and the reports only read configuration data; loading torch
costs them seconds and hundreds of megabytes each.
"""

import subprocess
import sys

import pytest

TORCH_FREE = [
    "libero_ivra.presets",
    "libero_ivra.spec",
    "libero_ivra.checkpoints",
    "libero_ivra.hub",
    "libero_ivra.store",
    "libero_ivra.stats",
    "libero_ivra.sim.libero_env",
    "libero_ivra.run.pool",
    "libero_ivra.run.workers",
    "libero_ivra.report.compare",
    "libero_ivra.report.writer",
    "libero_ivra.report.tables",
    "libero_ivra.report.sweep",
    "libero_ivra.campaigns.sweep",
    "libero_ivra.planning",
]


@pytest.mark.parametrize("module", TORCH_FREE)
def test_layer_does_not_import_torch(module):
    code = f"import sys, {module}; print(sorted(m for m in ('torch', 'transformers', 'timm') if m in sys.modules))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]", f"{module} pulls in {done.stdout.strip()}"


def test_package_exposes_the_entry_points_lazily():
    code = ("import sys, libero_ivra; assert 'torch' not in sys.modules; "
            "from libero_ivra import build_spec, execute, build_policy, ExecutionOptions, Store, compare; "
            "print(execute.__module__, build_policy.__module__)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["libero_ivra.run.runner", "libero_ivra.policies"]


def test_the_spec_does_not_import_the_policies():
    """Locating a checkpoint is resource resolution, above the spec: no circle between spec and policies."""
    code = "import sys, libero_ivra.spec; print('libero_ivra.policies' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"


def test_the_hub_has_one_module_under_both_names():
    import libero_ivra.hub
    import libero_ivra.policies.hub

    assert libero_ivra.policies.hub is libero_ivra.hub
