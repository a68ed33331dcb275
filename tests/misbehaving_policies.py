"""Policies of one's own that misbehave, named by import path in the tests of issue 35 (points 3, 4, 5, 8)."""

from __future__ import annotations

import sys
import time

import numpy as np

from libero_ivra.policies.plumbing import ZeroPolicy


class _Own(ZeroPolicy):
    def __init__(self, preset, *, suite, checkpoint, ivra, device) -> None:
        super().__init__(preset.protocol)
        self.checkpoint = checkpoint


class ReadsItsCheckpoint(_Own):
    """Reads a file of the checkpoint it is given (``--checkpoint``), as docs/policies.md promises."""

    def __init__(self, preset, *, suite, checkpoint, ivra, device) -> None:
        super().__init__(preset, suite=suite, checkpoint=checkpoint, ivra=ivra, device=device)
        self.gain = float((checkpoint.folder / "gain.txt").read_text())


class RaisesInInit(_Own):
    def __init__(self, preset, *, suite, checkpoint, ivra, device) -> None:
        raise ValueError("no such weights")


class RaisesInReset(_Own):
    def reset(self, slot, seed) -> None:
        raise RuntimeError("reset is broken")


class MisbehavesInAct(_Own):
    """One slot, episodes in order: the first gets strings for actions, the second ``sys.exit(0)``, the
    third's ``reset`` raises, and in the fourth ``act`` never returns."""

    def __init__(self, preset, *, suite, checkpoint, ivra, device) -> None:
        super().__init__(preset, suite=suite, checkpoint=checkpoint, ivra=ivra, device=device)
        self.episodes = 0

    def reset(self, slot, seed) -> None:
        self.episodes += 1
        if self.episodes == 3:
            raise RuntimeError("reset is broken")

    def observes_next(self, slot) -> bool:
        return True

    def act(self, slots, frames, instructions):
        if self.episodes == 1:
            shape = frames[0]["agentview"].shape
            if shape != (48, 64, 3):  # the test's preset renders 48 x 64 (image_size = [48, 64])
                raise AssertionError(f"rendered {shape}")
            return np.array([["0.5"] * 7 for _ in slots])
        if self.episodes == 2:
            sys.exit(0)
        time.sleep(3600)
