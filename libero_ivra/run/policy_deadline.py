"""The deadline of one policy call (``reset``, ``act``): ``$LIBERO_IVRA_POLICY_TIMEOUT_S`` seconds.

The simulator workers have their own deadline (``LIBERO_IVRA_WORKER_TIMEOUT_S``); the policy runs in
the evaluating process, so its deadline is a timer there. The default, 600 s, leaves room for the
first call of a 7B model on a GPU (CUDA context, kernel loading and the first forward take tens of
seconds; far longer on a shared or throttled card) and is still far below "forever".

Past the deadline ``PolicyTimeout`` is raised inside the call (SIGALRM, in the main thread), and the
scheduler ends the run with one line naming the step and the batch; what was stored stays stored, and
the same command resumes. A call stuck inside C code (a hung CUDA kernel) cannot be interrupted: if
it has not returned ``GRACE_S`` seconds later, or the loop runs outside the main thread (a Ray
actor), a watchdog writes the line to stderr and ends the process with exit code 2. Every episode
committed before then is in the store (each is its own transaction).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

from libero_ivra.errors import UserError
from libero_ivra.options import seconds_from_env

TIMEOUT_ENV = "LIBERO_IVRA_POLICY_TIMEOUT_S"
DEFAULT_S = 600.0
RANGE_S = (1.0, 86400.0)
#: How long a call that ignored the interruption gets before the process ends.
GRACE_S = 30.0
#: The exit code of a process ended by the watchdog (a run stopped by a policy it was given).
WATCHDOG_EXIT = 2


class PolicyTimeout(UserError):
    """A policy call ran past its deadline: the run stops with this one line."""


def policy_deadline_s() -> float:
    """Seconds one policy call may take: ``$LIBERO_IVRA_POLICY_TIMEOUT_S``, checked."""
    return seconds_from_env(TIMEOUT_ENV, DEFAULT_S, *RANGE_S)


class _Watchdog:
    """One thread per process that ends it once an armed deadline has passed. It looks once a
    second, so arming and disarming set a number and cost no thread switch."""

    def __init__(self) -> None:
        self._due: tuple[float, str] | None = None
        self._thread: threading.Thread | None = None

    def arm(self, seconds: float, message: str) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._watch, name="policy-deadline", daemon=True)
            self._thread.start()
        self._due = (time.monotonic() + seconds, message)

    def disarm(self) -> None:
        self._due = None

    def _watch(self) -> None:
        while True:
            time.sleep(1.0)
            due = self._due  # one read: the loop may disarm it meanwhile
            if due is not None and time.monotonic() >= due[0]:
                _end_process(due[1])


_WATCHDOG = _Watchdog()


@contextmanager
def deadline(seconds: float, what: str) -> Iterator[None]:
    """Run the block within ``seconds``, else raise ``PolicyTimeout`` (or end the process, see above)."""
    message = (f"the policy's {what} did not return within {seconds:g} s "
               f"(${TIMEOUT_ENV}); the run stops")
    main = threading.current_thread() is threading.main_thread()
    previous = None
    if main:
        def interrupt(signum, frame):
            raise PolicyTimeout(message)

        previous = signal.signal(signal.SIGALRM, interrupt)
        signal.setitimer(signal.ITIMER_REAL, seconds)
    _WATCHDOG.arm(seconds + (GRACE_S if main else 0.0), message)
    try:
        yield
    finally:
        _WATCHDOG.disarm()
        if previous is not None:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, previous)


def _end_process(message: str) -> None:
    sys.stderr.write(f"error: {message} (a call that cannot be interrupted: the process ends)\n")
    sys.stderr.flush()
    os._exit(WATCHDOG_EXIT)
