"""Episode videos: written, readable, one frame per policy step plus the first, path stored."""

from __future__ import annotations

from pathlib import Path

import imageio_ffmpeg
import numpy as np

from libero_ivra.options import ExecutionOptions
from libero_ivra.run.runner import execute
from libero_ivra.spec import EpisodeKey, build_spec
from libero_ivra.store import STORE_NAME, Store
from libero_ivra.video import VideoRecorder

QUICK_RANDOM = Path(__file__).parent / "fixtures" / "quick-random.toml"  # 96 px, 2 settle steps


def count_frames(path) -> tuple[int, tuple[int, int]]:
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = reader.__next__()
    n = sum(1 for _ in reader)
    return n, meta["size"]


def test_first_trial_of_each_task_is_filmed_and_its_path_stored(tmp_path):
    spec = build_spec(suite="goal", model=str(QUICK_RANDOM), tasks=(0,), trials=2, max_steps=4)
    out = tmp_path / "out"
    run, _ = execute(spec, out, ExecutionOptions(workers=1, video=1))
    with Store.open(out / STORE_NAME) as store:
        rows = {r.trial: r for r in store.episodes(run)}
    assert rows[1].video_path is None
    video = out / rows[0].video_path
    assert video.is_file() and video.suffix == ".mp4"
    frames, (width, height) = count_frames(video)
    assert frames == rows[0].steps + 1
    assert width % 16 == 0 and height % 16 == 0 and height > 96


def test_clip_tiles_cameras_and_pads_to_macroblocks(tmp_path):
    recorder = VideoRecorder(tmp_path, "videos/r", 1, ("agentview", "wrist"), rotate_180=False)
    key = EpisodeKey("libero_goal", 3, 0)
    assert recorder.wants(key) and not recorder.wants(EpisodeKey("libero_goal", 3, 1))
    clip = recorder.open(key, "put the bowl on the plate and then open the top drawer of the cabinet")
    rng = np.random.default_rng(0)
    for _ in range(7):
        clip.add({"agentview": rng.integers(0, 255, (50, 50, 3), np.uint8),
                  "wrist": rng.integers(0, 255, (50, 50, 3), np.uint8)})
    relative = clip.save(success=False, error="EGLError: boom")
    assert relative == "videos/r/libero_goal/task03_trial00.mp4"
    frames, (width, height) = count_frames(tmp_path / relative)
    assert frames == 7 and width == 112 and height % 16 == 0
