"""Env slots: where episodes run. The scheduler talks to a pool; the pool never sees the policy.

A pool has ``n_slots`` env slots. ``start`` puts episodes into slots (reset, fixed initial
state, settle phase) and ``step`` advances the given slots by one action each. Both take and
return dicts keyed by slot so that a pool of worker processes can serve them in parallel, and
the set of slots whose resulting frames will be read (``observe``): only those are rendered,
unless the pool renders every step (the slower path, kept to show that results are the same).

A result with ``lost`` set means the process serving the slot died (segfault, driver abort,
out-of-memory kill): the episode itself is not at fault and may be run again from its start.
A start result with ``setup`` set means the slot could not be set up at all (the task's env did
not build, or the protocol asked for something the simulator cannot give, a ``UserError``): that
failure would hit every episode, so it stops the run instead of being stored. Any other
``error`` is the episode's own failure and is stored as such.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from libero_ivra.errors import UserError, describe
from libero_ivra.presets import Protocol
from libero_ivra.sim.libero_env import Frames, LiberoTaskEnv, frame_digest
from libero_ivra.spec import EpisodeKey


@dataclass
class StartResult:
    frames: Frames | None  # None when not observed (or on error)
    instruction: str
    first_frame_hash: str | None
    error: str | None = None
    lost: bool = False
    setup: bool = False  # the error is a set-up failure that every episode would meet


@dataclass
class StepResult:
    frames: Frames | None  # None when not observed (or on error)
    done: bool
    error: str | None = None
    lost: bool = False


class SetupFailure(UserError):
    """A slot could not be set up (see ``StartResult.setup``): the run stops with this one line."""


class EnvSlot:
    """One env slot: keeps the current task's env and reuses it across that task's trials.

    ``hard_reset``: its env starts each trial with LIBERO's hard reset instead of the fast one.
    Both settings may change between episodes (the next ``start`` takes them).
    """

    def __init__(self, protocol: Protocol, render_every_step: bool = False, hard_reset: bool = False) -> None:
        self.protocol = protocol
        self.render_every_step = render_every_step
        self.hard_reset = hard_reset
        self._task: tuple[str, int] | None = None
        self._env: LiberoTaskEnv | None = None

    def _env_for(self, key: EpisodeKey) -> LiberoTaskEnv:
        if self._env is None or self._task != (key.suite, key.task_id):
            self.close()
            self._env = LiberoTaskEnv(key.suite, key.task_id, self.protocol, hard_reset=self.hard_reset)
            self._task = (key.suite, key.task_id)
        return self._env

    def start(self, key: EpisodeKey, observe: bool) -> StartResult:
        """Reset into ``key``'s initial state (always rendered: the first-frame hash), then settle.

        ``observe``: the frames after the settle phase will be read, so its last step renders.
        """
        try:
            env = self._env_for(key)
        except Exception as e:  # noqa: BLE001 - the task's env does not build: a set-up failure
            self.close()
            return StartResult(None, "", None, describe(e), setup=True)
        try:
            env.hard_reset = self.hard_reset
            frames = env.start(key.trial)
            first = frame_digest(frames, self.protocol.cameras)
            # Settle phase: the protocol's wait action; ``done`` is not checked (run_libero_eval.py).
            last = self.protocol.wait_steps - 1
            for i in range(self.protocol.wait_steps):
                frames, _ = env.step(np.asarray(self.protocol.wait_action), self._renders(observe and i == last))
            if self.protocol.control == "absolute":  # the settle steps ran as delta commands (LiberoEnv.reset)
                env.use_absolute_control()
            return StartResult(frames if observe or self.render_every_step else None, env.instruction, first)
        except UserError as e:  # e.g. a layout stream that cannot be read: no episode could start
            self.close()
            return StartResult(None, "", None, str(e), setup=True)
        except Exception as e:  # noqa: BLE001 - stored with the episode, the run goes on
            self.close()
            return StartResult(None, "", None, describe(e))

    def step(self, action: np.ndarray, observe: bool) -> StepResult:
        try:
            frames, done = self._env.step(action, self._renders(observe))
            return StepResult(frames, done)
        except Exception as e:  # noqa: BLE001
            self.close()
            return StepResult(None, False, describe(e))

    def _renders(self, observed: bool) -> bool:
        return observed or self.render_every_step

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
        self._env, self._task = None, None
