"""The simulator workers of the last run, kept warm for the next run of this process that needs the same ones.

A run's first episode waits seconds for its workers: a fresh interpreter imports robosuite, MuJoCo
compiles the task's scene (meshes and textures) and a render context is made for it. The runs of one
command (``compare``'s arms, a ``sweep``'s cells, ``nightly``'s arms, ``crosscheck``) and the runs of
one Python session mostly use the same protocol on the same tasks, so the pool of a run that ended
cleanly is kept, idle, and handed to the next run that would have started an identical one: the
same protocol, slots and workers, started under the same environment variables
(a spawned worker inherits them; ``MUJOCO_EGL_DEVICE_ID``, ``CUDA_VISIBLE_DEVICES`` and the like
decide how it renders), all but ``PYTEST_CURRENT_TEST``, which pytest rewrites for every test and
no worker reads. Rendering every step and the hard reset are the run's own settings, taken by each
episode's start.

No result depends on it. Every episode starts from its own key: the fast reset restores the scene
and the global RNG is placed from the key alone, as between the trials of one run
(``sim/resets.py``), so an episode in a kept worker is the episode a new worker gives, bit for bit
(``tests/test_warm_pools.py``).

At most one pool is kept, and never beside a running one: a run that needs other workers closes it
first. A run that ends with an error or an interrupt closes its pool (a worker may be mid-step). The
kept pool is closed when the process exits, or by :func:`close_warm_pool`.
"""

from __future__ import annotations

import atexit
import contextlib
import os
from collections.abc import Iterator

from libero_ivra.presets import Protocol
from libero_ivra.run.workers import ProcessPool

#: Environment variables that change between runs of one process and that no worker reads.
_UNREAD_VARIABLES = frozenset({"PYTEST_CURRENT_TEST"})

_kept: tuple[tuple, ProcessPool] | None = None


def _identity(protocol: Protocol, n_slots: int, n_workers: int) -> tuple:
    return protocol, n_slots, n_workers, tuple(sorted(item for item in os.environ.items() if item[0] not in _UNREAD_VARIABLES))


@contextlib.contextmanager
def warm_pool(protocol: Protocol, n_slots: int, n_workers: int, *, render_every_step: bool = False,
              hard_reset: bool = False) -> Iterator[ProcessPool]:
    """A :class:`ProcessPool` for one run: the kept one where it is the same, else a new one; kept again after a clean run."""
    global _kept
    identity = _identity(protocol, n_slots, n_workers)
    if _kept is not None and _kept[0] == identity:
        pool, _kept = _kept[1], None
        pool.render_every_step, pool.hard_reset = render_every_step, hard_reset
    else:
        close_warm_pool()
        pool = ProcessPool(protocol, n_slots=n_slots, n_workers=n_workers, render_every_step=render_every_step,
                           hard_reset=hard_reset)
    try:
        yield pool
    except BaseException:
        pool.close()
        raise
    _kept = identity, pool


def close_warm_pool() -> None:
    """Stop the kept workers, if any (their memory and render contexts are freed)."""
    global _kept
    kept, _kept = _kept, None
    if kept is not None:
        kept[1].close()


atexit.register(close_warm_pool)
