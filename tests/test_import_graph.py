"""The store, spec, presets, simulator and report layers never import torch, and the package has no import cycle.

Simulator workers, the store and the reports only read configuration data; loading torch
costs them seconds and hundreds of megabytes each.
"""

import ast
import subprocess
import sys
from pathlib import Path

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
    # A run against a policy server loads no torch on the simulators' machine.
    "libero_ivra.serving.client",
    "libero_ivra.policies.remote",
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


PACKAGE = Path(__file__).resolve().parent.parent / "libero_ivra"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Every module of the package and the package modules it imports, wherever the import stands (module
    level, inside a function, under ``TYPE_CHECKING``). ``from P import n`` is an edge to ``P.n`` when that
    is a module, else to ``P``. Importing ``P.m`` runs ``P``'s ``__init__`` first, but that is no edge of
    ``P.m``'s: a package's ``__init__`` handing on its modules' names makes no circle."""
    files = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        edges = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in files else base for a in node.names]
            else:
                continue
            edges |= {t for t in targets if t in files and t != name}
        graph[name] = edges
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of ``graph`` as a list of modules (the first repeated at the end), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(module: str) -> list[str] | None:
        state[module] = 1
        path.append(module)
        for target in sorted(graph[module]):
            if state.get(target) == 1:
                return path[path.index(target):] + [target]
            if target not in state:
                found = visit(target)
                if found:
                    return found
        path.pop()
        state[module] = 2
        return None

    for module in sorted(graph):
        if module not in state:
            found = visit(module)
            if found:
                return found
    return None


def test_the_package_has_no_import_cycle():
    """A module never imports from a floor above it, function-level imports included."""
    graph = import_graph()
    assert len(graph) > 100 and "libero_ivra.cli.runs" in graph["libero_ivra.cli.app"]
    cycle = find_cycle(graph)
    assert cycle is None, "import circle: " + " -> ".join(cycle)


def test_the_cycle_finder_finds_a_planted_circle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set()}
    assert find_cycle(graph) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None
