"""docs/architecture.md names every room of the package (a top-level module or subpackage) and the
floor it stands on, as the code's imports place it: a room's floor is one more than the highest floor
it imports from. The import graph is tests/test_import_graph.py's (function-level imports included)."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_docs_tables import tables  # noqa: E402
from test_import_graph import import_graph  # noqa: E402

DOC = Path(__file__).resolve().parent.parent / "docs" / "architecture.md"
#: Modules whose room is not their folder's (the doc says why): the models' affinity adapters,
#: which only the affinity command loads, belong to the affinity room; the server half of serving/
#: (the server over policies/, hosting over run/) stands above the wire half the policies use.
ROOM_OF = {r"libero_ivra\.policies\.\w+\.affinity": "affinity", r"libero_ivra\.serving\.server": "serving/server",
           r"libero_ivra\.serving\.hosting": "serving/hosting"}


def room(module: str) -> str:
    for pattern, name in ROOM_OF.items():
        if re.fullmatch(pattern, module):
            return name
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def room_floors(graph: dict[str, set[str]]) -> dict[str, int]:
    """Each room's floor; a circle between rooms is an error naming the imports that make it."""
    rooms: dict[str, set[str]] = {}
    for module, targets in graph.items():
        rooms.setdefault(room(module), set()).update(room(t) for t in targets)
    for name in rooms:
        rooms[name].discard(name)
    floors: dict[str, int] = {}
    path: list[str] = []

    def floor(name: str) -> int:
        if name in path:
            circle = path[path.index(name):] + [name]
            edges = [next(f"{m} -> {t}" for m in sorted(graph) if room(m) == a
                          for t in sorted(graph[m]) if room(t) == b) for a, b in zip(circle, circle[1:])]
            raise AssertionError(f"rooms {' -> '.join(circle)} import each other: {', '.join(edges)}")
        if name not in floors:
            path.append(name)
            floors[name] = 1 + max((floor(t) for t in rooms[name]), default=-1)
            path.pop()
        return floors[name]

    for name in rooms:
        floor(name)
    return floors


def documented_floors() -> dict[str, int]:
    (_, rows), = [t for t in tables(DOC) if t[1][0][:2] == ["floor", "room"]]
    return {re.sub(r"\.py$|/$", "", r[1].strip("`")): int(r[0]) for r in rows[2:]}


def test_the_architecture_page_gives_every_room_its_floor():
    floors = room_floors(import_graph())
    assert len(floors) > 20 and floors["errors"] == 0 and floors["cli"] == max(floors.values())
    assert documented_floors() == floors


def test_a_room_that_imports_upward_is_named():
    graph = {"libero_ivra.a": {"libero_ivra.b.x"}, "libero_ivra.b.x": set(), "libero_ivra.b.y": {"libero_ivra.a"}}
    with pytest.raises(AssertionError, match="libero_ivra.b.y -> libero_ivra.a"):
        room_floors(graph)
