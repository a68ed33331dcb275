"""Episode videos: the first N trials of each task saved as MP4 (``--video N``).

The frames are the ones the policy saw (every camera it asked for, side by side), shown in
the upright orientation OpenVLA's rollout videos use: presets that feed raw robosuite
frames (OpenGL rows, upside down) are rotated 180 degrees for viewing only. A band above
the picture carries the instruction, a band below the step and the outcome. The outcome is
only known at the end, so a clip keeps its frames in memory until it is saved (about
0.2 MB per frame at 256x256); only the episodes chosen for video are held.

Which episodes get a video depends on the key alone (trial < N), never on scheduling, so a
resumed or differently laid out run records the same episodes. Paths are stored relative to
the output folder, so a results folder can be moved as a whole.
"""

from __future__ import annotations

import os
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from libero_ivra.errors import UserError
from libero_ivra.presets import Protocol
from libero_ivra.spec import EpisodeKey

FPS = 20  # LIBERO's control frequency: the video plays in simulated real time
_BLOCK = 16  # H.264 macroblock: frame sides are padded to a multiple of it
_TEXT = (255, 255, 255)
_BAND = (24, 24, 24)
_OUTCOME_COLOURS = {"success": (80, 220, 100), "failure": (240, 90, 80), "error": (250, 190, 60)}


def _round_up(n: int, block: int = _BLOCK) -> int:
    return -(-n // block) * block


def outcome_of(success: bool, error: str | None) -> str:
    return "error" if error is not None else ("success" if success else "failure")


class Clip:
    """The frames of one episode, written to disk by :meth:`save`."""

    def __init__(self, path: Path, relative: str, instruction: str, cameras: Sequence[str], upright: bool) -> None:
        self._path = path
        self._relative = relative
        self._instruction = instruction
        self._cameras = tuple(cameras)
        self._upright = upright
        self._frames: list[np.ndarray] = []

    def add(self, frames: Mapping[str, np.ndarray]) -> None:
        views = [frames[c] if self._upright else frames[c][::-1, ::-1] for c in self._cameras]
        self._frames.append(np.concatenate(views, axis=1))

    def __len__(self) -> int:
        return len(self._frames)

    def save(self, success: bool, error: str | None) -> str | None:
        """Encode the clip; return its path relative to the output folder (None if it holds no frame)."""
        if not self._frames:
            return None
        import imageio_ffmpeg

        outcome = outcome_of(success, error)
        height, width = self._frames[0].shape[:2]
        font = ImageFont.load_default(size=max(10, width // 26))
        top = _top_band(self._instruction, width, font)
        bottom_h = font.size + 8
        total_h = _round_up(top.shape[0] + height + bottom_h)
        bottom_h = total_h - top.shape[0] - height
        out_w = _round_up(width)

        self._path.parent.mkdir(parents=True, exist_ok=True)
        partial = self._path.with_name(self._path.name + ".partial.mp4")
        writer = imageio_ffmpeg.write_frames(
            str(partial), (out_w, total_h), fps=FPS, codec="libx264", pix_fmt_out="yuv420p",
            macro_block_size=1, output_params=["-crf", "23"],
        )
        writer.send(None)
        try:
            canvas = np.empty((total_h, out_w, 3), dtype=np.uint8)
            canvas[:] = _BAND
            canvas[: top.shape[0], :width] = top
            for i, frame in enumerate(self._frames):
                canvas[top.shape[0]: top.shape[0] + height, :width] = frame
                canvas[top.shape[0] + height:, :width] = _bottom_band(
                    f"step {i}/{len(self._frames) - 1}", outcome, width, bottom_h, font)
                writer.send(np.ascontiguousarray(canvas))
        finally:
            writer.close()
        os.replace(partial, self._path)
        self._frames.clear()
        return self._relative


def _top_band(instruction: str, width: int, font: ImageFont.FreeTypeFont) -> np.ndarray:
    chars = max(8, int(width / (font.size * 0.55)))
    lines = textwrap.wrap(instruction, chars) or [""]
    line_h = font.size + 3
    band = Image.new("RGB", (width, 6 + line_h * len(lines)), _BAND)
    draw = ImageDraw.Draw(band)
    for i, line in enumerate(lines):
        draw.text((4, 3 + i * line_h), line, fill=_TEXT, font=font)
    return np.asarray(band)


def _bottom_band(step: str, outcome: str, width: int, height: int, font: ImageFont.FreeTypeFont) -> np.ndarray:
    band = Image.new("RGB", (width, height), _BAND)
    draw = ImageDraw.Draw(band)
    draw.text((4, 3), step, fill=_TEXT, font=font)
    draw.text((width - 4, 3), outcome, fill=_OUTCOME_COLOURS[outcome], font=font, anchor="ra")
    return np.asarray(band)


class VideoRecorder:
    """Chooses the episodes to film and opens a :class:`Clip` for each.

    ``out_dir`` is the run's output folder (or a scratch folder whose files are shipped to it);
    files go to ``out_dir/folder/<suite>/task<T>_trial<N>.mp4``.
    """

    def __init__(self, out_dir: Path, folder: str, per_task: int, cameras: Sequence[str], rotate_180: bool) -> None:
        self.out_dir = Path(out_dir)
        self.folder = folder
        self.per_task = per_task
        self._cameras = tuple(cameras)
        self._upright = rotate_180

    @classmethod
    def for_run(cls, out_dir: Path, folder: str, per_task: int, protocol: Protocol) -> "VideoRecorder | None":
        """The recorder a run asks for, or None when it films nothing."""
        return cls(out_dir, folder, per_task, protocol.cameras, protocol.rotate_180) if per_task else None

    def wants(self, key: EpisodeKey) -> bool:
        return key.trial < self.per_task

    def open(self, key: EpisodeKey, instruction: str) -> Clip:
        relative = f"{self.folder}/{key.suite}/task{key.task_id:02d}_trial{key.trial:02d}.mp4"
        return Clip(inside(self.out_dir, relative), relative, instruction, self._cameras, self._upright)


def inside(root: Path, relative: str) -> Path:
    """``root / relative``, refused (UserError) unless it resolves to a path inside ``root``."""
    path = (Path(root) / relative).resolve()
    if not path.is_relative_to(Path(root).resolve()):
        raise UserError(f"{relative!r} would be written outside the output folder {root}")
    return path
