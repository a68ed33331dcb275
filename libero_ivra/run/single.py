"""One episode in one simulator worker process, for replays and figures.

Runs use the same pool, so a replayed or illustrated episode gets exactly the reset, settle
phase and rendering of the run that stored it, and EGL never shares a process with the model.
"""

from __future__ import annotations

import numpy as np

from libero_ivra.presets import Protocol
from libero_ivra.run.pool import SetupFailure, StartResult, StepResult
from libero_ivra.run.workers import ProcessPool
from libero_ivra.spec import EpisodeKey


class SingleEpisode:
    def __init__(self, protocol: Protocol) -> None:
        self._pool = ProcessPool(protocol, n_slots=1, n_workers=1)

    def start(self, key: EpisodeKey) -> StartResult:
        """Reset to the key's initial state and settle; the frames are those the policy sees first."""
        result = self._pool.start({0: key}, observe={0})[0]
        if result.setup:
            raise SetupFailure(f"cannot set up {key.suite} task {key.task_id}: {result.error}")
        if result.error:
            raise RuntimeError(f"{key.suite} task {key.task_id} trial {key.trial} could not start: {result.error}")
        return result

    def step(self, action: np.ndarray, observe: bool = True) -> StepResult:
        """One step; its frames are rendered and returned only when ``observe`` is set."""
        result = self._pool.step({0: action}, observe={0} if observe else ())[0]
        if result.error:
            raise RuntimeError(f"simulator step failed: {result.error}")
        return result

    def close(self) -> None:
        self._pool.close()

    def __enter__(self) -> "SingleEpisode":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
