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


@contextmanager
def deadline(seconds: float, what: str) -> Iterator[None]:
    """Run the block within ``seconds``, else raise ``PolicyTimeout`` (or end the process, see above)."""
    message = (f"the policy's {what} did not return within {seconds:g} s "
               f"(${TIMEOUT_ENV}); the run stops")
    watchdog = threading.Timer(seconds + (GRACE_S if _in_main_thread() else 0.0), _end_process, (message,))
    watchdog.daemon = True
    previous = None
    if _in_main_thread():
        def interrupt(signum, frame):
            raise PolicyTimeout(message)

        previous = signal.signal(signal.SIGALRM, interrupt)
        signal.setitimer(signal.ITIMER_REAL, seconds)
    watchdog.start()
    try:
        yield
    finally:
        watchdog.cancel()
        if previous is not None:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, previous)


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def _end_process(message: str) -> None:
    sys.stderr.write(f"error: {message} (a call that cannot be interrupted: the process ends)\n")
    sys.stderr.flush()
    os._exit(WATCHDOG_EXIT)
