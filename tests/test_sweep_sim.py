"""Tiny real sweeps through the simulator: a baseline and a 2-cell grid on 1 task x 2 trials, resumed; a grid
the model cannot run is refused before any episode."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from libero_ivra.cli import main
from libero_ivra.store import STORE_NAME, Store

#: 96 px, 2 settle steps, random actions; it accepts IVRA (the plumbing random policy refuses it)
STAND_IN = Path(__file__).parent / "fixtures" / "stand-in.toml"


def test_sweep_runs_a_paired_grid_and_resumes(tmp_path, capsys):
    args = ["sweep", "--suite", "goal", "--model", str(STAND_IN), "--tasks", "0", "--trials", "2",
            "--max-steps", "3", "--ivra-lambda", "0.2,0.4", "--out", str(tmp_path)]
    main(args)
    assert "2 episodes x (2 cells + 1 baseline) = 6 episodes" in capsys.readouterr().out
    (folder,) = (tmp_path / "reports").glob("sweep_*")  # a report among the others, on their index page
    assert f'href="{folder.name}/report.html"' in (tmp_path / "reports" / "index.html").read_text()
    doc = json.loads((folder / "report.json").read_text())
    assert doc["kind"] == "sweep" and doc["warnings"] == []
    ((baseline, cells),) = doc["source"]["suites"]
    (suite,) = doc["suites"]
    assert [c["ivra"]["lam"] for c in suite["cells"]] == [0.2, 0.4]
    assert all(c["episodes"] == 2 for c in suite["cells"])
    with Store.open(tmp_path / STORE_NAME) as store:
        assert len(store.run_names()) == 3  # the baseline ran once
        base = {e.key: e for e in store.episodes(baseline)}
        for cell in cells:
            eps = store.episodes(cell)
            assert {e.key for e in eps} == set(base)
            assert all(e.seed == base[e.key].seed and e.first_frame_hash == base[e.key].first_frame_hash
                       for e in eps)
    assert (folder / "report.html").read_text().count("data:image/png;base64,") == 1
    (folder / "report.html").unlink()
    main(["report", str(tmp_path)])  # `report OUT` re-renders the sweep with the other reports
    assert f"re-rendered {folder / 'report.html'}" in capsys.readouterr().out and (folder / "report.html").is_file()

    main(args)  # everything is stored: the sweep resumes its runs and only rewrites the report
    assert json.loads((folder / "report.json").read_text())["source"]["suites"] == [[baseline, cells]]
    with Store.open(tmp_path / STORE_NAME) as store:
        assert len(store.run_names()) == 3


def test_a_layer_past_the_models_depth_stops_the_sweep_before_any_episode(tiny_checkpoints, tmp_path, capsys):
    """The tiny OpenVLA has 32 language-model layers: 30 and 31 exist, 32 and 33 (a stack of 4 from 30) do not."""
    args = ["sweep", "--suite", "goal", "--model", "openvla", "--checkpoint", str(tiny_checkpoints / "openvla"),
            "--tasks", "0", "--trials", "1", "--max-steps", "1", "--ivra-layer", "0,30", "--ivra-layer-count", "1,4",
            "--out", str(tmp_path)]
    with pytest.raises(SystemExit) as exc:
        main(args)
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and err == "error: IVRA layer 32 is out of range for a model with 32 layers", err
    assert not (tmp_path / STORE_NAME).exists()  # neither the baseline nor any other grid point ran
