"""Deterministic replay of a stored episode, and a strip of its frames.

An episode is fully determined by its key and its stored actions: a simulator worker starts it
exactly as a run does (same reset, initial state and settle phase) and the actions are applied
in order. This is how a failed trial can be looked at after the fact.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from libero_ivra.presets import Protocol
from libero_ivra.run.single import SingleEpisode
from libero_ivra.spec import EpisodeKey


@dataclass(frozen=True)
class Replay:
    frames: list[tuple[int, np.ndarray]]  # (policy step, first camera's frame) pairs; step 0 = before the first action
    done_at: int | None  # policy step at which the env reported success, None if never
    first_frame_hash: str  # equals the stored episode's hash when the initial state renders the same


def replay(protocol: Protocol, key: EpisodeKey, actions: np.ndarray, n_frames: int = 8) -> Replay:
    """Re-run an episode and keep ``n_frames`` evenly spaced frames (the first and last included)."""
    keep = set(np.linspace(0, len(actions), num=min(n_frames, len(actions) + 1)).round().astype(int).tolist())
    camera = protocol.cameras[0]
    frames, done_at = [], None
    with SingleEpisode(protocol) as episode:
        started = episode.start(key)
        if 0 in keep:
            frames.append((0, started.frames[camera]))
        for step, action in enumerate(actions, start=1):
            result = episode.step(action)
            if result.done and done_at is None:
                done_at = step
            if step in keep:
                frames.append((step, result.frames[camera]))
    return Replay(frames, done_at, started.first_frame_hash)


def write_strip(frames: list[tuple[int, np.ndarray]], path: Path, title: str) -> Path:
    """One PNG: the frames side by side, each labelled with its policy step, under a title line."""
    h, w = frames[0][1].shape[:2]
    strip = Image.new("RGB", (w * len(frames), h + 36), "white")
    draw = ImageDraw.Draw(strip)
    draw.text((6, 4), title, fill="black")
    for i, (step, img) in enumerate(frames):
        strip.paste(Image.fromarray(img), (i * w, 36))
        draw.text((i * w + 4, 22), f"step {step}", fill="black")
    path.parent.mkdir(parents=True, exist_ok=True)
    strip.save(path)
    return path
