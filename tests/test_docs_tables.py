"""Every Markdown table of the README and docs/ renders (as many cells in the header, the separator
and every row), and the protocol tables of docs/protocol.md say what the shipped suites and presets
hold: every preset is listed, pi05 included, with its protocol as loaded."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from markdown_it import MarkdownIt

from libero_ivra.presets import load_policy_preset, load_suite, policy_names

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
PROTOCOL = ROOT / "docs" / "protocol.md"
#: The step-limit column of the presets table, in its order.
STEP_SUITES = ("spatial", "object", "goal", "long", "90")


def _cells(line: str) -> list[str]:
    """The cells of one table line as GFM splits them: outer pipes dropped, every pipe but ``\\|`` a
    boundary, inside code spans too (a renderer drops the cells past the header's count)."""
    line = line.strip()
    line = line[1:] if line.startswith("|") else line
    line = line[:-1] if line.endswith("|") and not line.endswith("\\|") else line
    return [c.strip() for c in re.split(r"(?<!\\)\|", line)]


def tables(path: Path) -> list[tuple[int, list[list[str]]]]:
    """Every table markdown-it-py finds in ``path``, as (first line, rows of cells, the separator included),
    and every block that looks like a table (a header line and a ``|---|`` line) but is none."""
    text = path.read_text()
    lines = text.splitlines()
    md = MarkdownIt("commonmark").enable("table")
    found = {}
    for token in md.parse(text):
        if token.type == "table_open":
            first, last = token.map
            found[first] = [_cells(line) for line in lines[first:last]]
    fence = False
    for i, line in enumerate(lines[1:], start=1):  # a separator line outside code blocks that opened no table
        fence ^= line.lstrip().startswith("```")
        if not fence and re.fullmatch(r"\s*\|?\s*:?-{3,}:?\s*(\|\s*:?-{3,}:?\s*)*\|?\s*", line) and i - 1 not in found:
            found[i - 1] = [_cells(lines[i - 1]), _cells(line)]
    return sorted(found.items())


def test_the_pages_hold_tables_and_each_table_has_one_width():
    checked = 0
    for path in PAGES:
        for first, rows in tables(path):
            widths = [len(r) for r in rows]
            where = f"{path.relative_to(ROOT)}:{first + 1}"
            assert len(set(widths)) == 1, f"{where}: header, separator and rows have {widths} cells"
            assert len(rows) > 2, f"{where}: a table without rows"
            checked += 1
    assert checked >= 20  # README and docs/ hold dozens; a parser that finds none must fail here


def test_the_shape_check_catches_the_broken_tables_it_was_written_for(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("| a | b | c | d |\n|---|---|---|---|---|\n| 1 | 2 | 3 | 4 |\n\ntext\n\n"
                    "| | x | y | z | w |\n|---|---|---|---|\n| 1 | 2 | 3 | 4 | 5 |\n\n"
                    "| code | pipe |\n|---|---|\n| `a\\|b` | c \\| d |\n| `a|b` | c |\n")
    shapes = [[len(r) for r in rows] for _, rows in tables(page)]
    assert shapes == [[4, 5], [5, 4], [2, 2, 2, 3]]  # the first two do not render; an unescaped pipe splits code


def _table(heading: str) -> dict[str, list[str]]:
    """The rows of the first table after ``heading`` in docs/protocol.md, by their first cell (backticks dropped)."""
    text = PROTOCOL.read_text()
    start = text.index(heading)
    (first, rows), = [t for t in tables(PROTOCOL) if t[0] > text[:start].count("\n")][:1]
    return {r[0].strip("`"): r for r in rows[2:]}


def _ticked(values) -> str:
    return ", ".join(f"`{v}`" for v in values)


def _expand(cell: str) -> set[str]:
    """The names in a cell's code spans, ``a-{x,y}`` expanded to ``a-x`` and ``a-y``."""
    names = set()
    for span in re.findall(r"`([^`]+)`", cell):
        m = re.fullmatch(r"(.*)\{([^}]*)\}(.*)", span)
        names |= {m[1] + part + m[3] for part in m[2].split(",")} if m else {span}
    return names


def test_the_suites_table_is_the_shipped_suites():
    rows = _table("Suite protocols live in")
    assert list(rows) == ["spatial", "object", "goal", "long", "90"]
    for name, (_, benchmark, tasks, steps) in rows.items():
        suite = load_suite(name)
        assert (benchmark, tasks, steps) == (suite.benchmark, str(suite.n_tasks), str(suite.max_steps)), name


@pytest.mark.parametrize("name", policy_names())
def test_the_presets_table_lists_every_shipped_preset_as_loaded(name):
    rows = _table("Policy presets live in")
    assert sorted(rows) == policy_names() and "pi05" in rows
    (_, kind, size, cameras, state, rotation, settle, steps, actions, layouts, simulator, checkpoints) = rows[name]
    preset = load_policy_preset(name)
    p = preset.protocol
    assert kind == f"`{preset.kind}`"
    assert size == f"{p.image_size} x {p.image_size}"
    assert cameras == _ticked(p.cameras)
    assert state == (_ticked(p.state) if p.state else "none")
    assert rotation == ("180 degrees" if p.rotate_180 else "none")
    assert settle == f"{p.wait_steps} steps of `[{', '.join(f'{v:g}' for v in p.wait_action)}]`"
    assert steps == " / ".join(str(p.max_steps_for(load_suite(s))) for s in STEP_SUITES)
    chunk = preset.model.get("chunk", preset.model.get("n_action_steps"))
    number = re.match(r"\d+", actions)
    if chunk:  # a chunk or n_action_steps the preset sets
        assert number and number[0] == str(chunk), actions
    else:  # one action per call, or the checkpoint's own n_action_steps
        assert actions == "1" or "the checkpoint's `n_action_steps`" in actions, actions
    assert layouts == f"`{p.layouts}`, `{p.reference_loop}` loop"
    assert simulator.startswith(f"`{p.simulator}` (")
    assert _expand(checkpoints) == set(preset.checkpoints.values()) or (checkpoints, preset.checkpoints) == ("none", {})
