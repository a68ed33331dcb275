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
    "libero_ivra.report.single",
    "libero_ivra.campaigns.reports",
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


def test_task_instructions_load_no_torch_and_no_init_states():
    """The tables' instructions come from the task list (and a _lan variant's BDDL), never the init-state files."""
    code = ("import sys, libero.libero.benchmark as b; from libero_ivra.sim.benchmarks import task_instructions; "
            "b.Benchmark.get_task_init_states = lambda *a: (_ for _ in ()).throw(AssertionError('init states')); "
            "print(len(task_instructions('libero_goal')), len(task_instructions('libero_10_lan')), "
            "sorted(m for m in ('torch', 'transformers', 'timm') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split("\n")[-2] == "10 10 []", done.stdout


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
