"""One tiny real A/B through the simulator: compare runs IVRA off and on and writes the report."""

from __future__ import annotations

import json

from planted_stores import STAND_IN, report_dir

from libero_ivra.cli import main
from libero_ivra.store import STORE_NAME, Store


def test_compare_runs_the_paired_ab_and_reports(tmp_path):
    # compare takes the execution options of run (here a video and an explicit batch).
    main(["compare", "--suite", "goal", "--model", STAND_IN, "--tasks", "0", "--trials", "1", "--max-steps", "2",
          "--out", str(tmp_path), "--video", "1", "--batch-size", "1"])
    doc = json.loads((report_dir(tmp_path) / "report.json").read_text())
    assert doc["kind"] == "compare" and doc["overall"]["episodes"] == 1
    assert doc["warnings"] == []  # same environment, and both sides saw the same first frame
    a, b = doc["source"]["pairs"][0]
    with Store.open(tmp_path / STORE_NAME) as store:
        (ea,), (eb,) = store.episodes(a), store.episodes(b)
        assert store.get_run(a).protocol_hash == store.get_run(b).protocol_hash
    assert ea.key == eb.key and ea.seed == eb.seed and ea.first_frame_hash and ea.first_frame_hash == eb.first_frame_hash
    assert (report_dir(tmp_path) / "report.html").read_text().count("data:image/png;base64,") == 2
    assert ea.video_path and eb.video_path and (tmp_path / ea.video_path).stat().st_size > 0
