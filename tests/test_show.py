"""Episode inspection: the stored record, and a deterministic replay into a frame strip."""

import re

from PIL import Image

from libero_ivra.cli import main
from libero_ivra.run.runner import execute
from libero_ivra.spec import build_spec


def test_show_prints_the_record_and_replays_frames(tmp_path, capsys):
    spec = build_spec(suite="goal", model="random", tasks=(1,), trials=1, max_steps=6)
    run, _ = execute(spec, tmp_path)
    capsys.readouterr()
    main(["show", run, "--task", "1", "--trial", "0", "--out", str(tmp_path), "--frames", "--n-frames", "4"])
    out = capsys.readouterr().out
    assert re.search(r"outcome: failure", out) and re.search(r"steps: 6\b", out)
    assert f"seed: {spec.episode_keys()[0].seed()}" in out
    assert "same initial frame" in out  # the replay starts from the stored initial state
    strip = Image.open(next((tmp_path / "frames").glob("*.png")))
    assert strip.size == (4 * 256, 256 + 36)
    # The suite may be named as on every other command (goal) or by its benchmark name.
    for suite in ("goal", "libero_goal"):
        main(["show", run, "--task", "1", "--trial", "0", "--out", str(tmp_path), "--suite", suite])
        assert "outcome: failure" in capsys.readouterr().out
