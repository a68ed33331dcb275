"""Simulator worker processes: env slots served in parallel, frames returned through shared memory.

Each worker is a fresh interpreter (``spawn``: nothing is inherited, so no EGL or CUDA state
from the parent leaks in; forked EGL contexts break, LeRobot PR #3274). It selects its EGL
device before MuJoCo is imported, proves that EGL works, and then serves one or more env
slots. The parent process keeps the policy: CUDA work and EGL readback in one process abort
at random (vla-eval ``docs/render-backends.md``), so they never share one.

Frames travel through one shared-memory block per worker, sized from the protocol
(slots x cameras x size x size x 3 bytes), written only for the slots whose frames were
rendered (those the scheduler said it would read); the pipe carries only small messages (and
the robot state the protocol asks for, read with those frames). Commands go
to every worker first and replies are collected afterwards, so workers step concurrently.

A worker that dies (segfault, driver abort, out-of-memory kill) is noticed through its
process sentinel; its slots' results come back ``lost`` with the cause, and the worker is
replaced on the next start in one of its slots. A worker that does not answer a call within
its deadline (frozen in the driver, stopped) is killed and treated the same way.

A worker whose parent is gone (killed with SIGKILL) notices it on its pipe, closes its envs and
exits without a word. Each launch of a worker gets a new frame block, whose name is removed as soon
as the worker has mapped it: the memory lives as long as a process maps it, and no kill of the
parent, the worker or both (a lost Ray actor takes its worker with it) leaves a block in /dev/shm.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import subprocess
import time
from collections.abc import Collection
from multiprocessing.connection import Connection, wait
from multiprocessing.shared_memory import SharedMemory

import numpy as np

from libero_ivra.errors import UserError
from libero_ivra.options import check_layout, seconds_from_env
from libero_ivra.presets import Protocol
from libero_ivra.run.pool import StartResult, StepResult
from libero_ivra.spec import EpisodeKey

_READY_TIMEOUT_S = 300.0  # a cold start imports robosuite and probes EGL; slow on loaded machines

#: Seconds a worker may take per slot to answer a step (a rendered CPU step takes ~0.15 s);
#: a start may build the task's env (seconds on a CPU) and gets ``_START_FACTOR`` times as long.
#: Settable from 1 s (below, a loaded CPU machine misses deadlines) to a day.
TIMEOUT_ENV = "LIBERO_IVRA_WORKER_TIMEOUT_S"
_STEP_TIMEOUT_S = 60.0
_TIMEOUT_RANGE_S = (1.0, 86400.0)
_START_FACTOR = 10


def step_deadline_s() -> float:
    """Seconds a worker may take per slot to answer a step: ``$LIBERO_IVRA_WORKER_TIMEOUT_S``, checked."""
    return seconds_from_env(TIMEOUT_ENV, _STEP_TIMEOUT_S, *_TIMEOUT_RANGE_S)


def call_deadline_s(op: str, n_slots: int) -> float:
    """How long one worker may take to answer ``op`` for ``n_slots`` slots (``$LIBERO_IVRA_WORKER_TIMEOUT_S`` per step)."""
    return step_deadline_s() * n_slots * (_START_FACTOR if op == "start" else 1)

_SIGNAL_HINTS = {
    signal.SIGKILL: "out-of-memory killer or kill -9",
    signal.SIGSEGV: "segmentation fault",
    signal.SIGABRT: "aborted, e.g. by the EGL or GPU driver",
    signal.SIGBUS: "bus error",
}


def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def egl_devices() -> list[int]:
    """EGL device indices for simulator workers, assigned round-robin.

    With ``CUDA_VISIBLE_DEVICES`` set (e.g. by Ray for an actor owning one GPU) the workers
    render on those GPUs; otherwise on every GPU ``nvidia-smi`` lists; without a GPU on
    device 0 (Mesa's software device). The values are used as EGL indices: on machines whose
    EGL enumeration order differs from CUDA's, rendering still spreads over the GPUs, only
    not necessarily on the policy's own one.
    """
    visible = [v.strip() for v in os.environ.get("CUDA_VISIBLE_DEVICES", "").split(",") if v.strip()]
    if visible and all(v.isdigit() for v in visible):
        return [int(v) for v in visible]
    try:
        out = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return [0]
    n = sum(line.startswith("GPU ") for line in out.stdout.splitlines()) if out.returncode == 0 else 0
    return list(range(n)) or [0]


def layout(workers: int | None, batch_size: int | None, episodes: int, cores: int | None = None) -> tuple[int, int]:
    """``(processes, slots)`` for a run.

    ``slots`` is the batch the policy sees each step; the slots are spread over ``processes``
    simulator workers. ``auto`` workers = the usable cores (simulation is CPU-bound physics,
    plus rendering on CPU-only machines), never more than the batch or the episodes to run.
    The batch defaults to one slot per worker. Neither number changes any result.
    """
    check_layout(workers, batch_size)
    episodes = max(1, episodes)
    if workers is None:
        workers = min(cores or usable_cores(), batch_size or episodes)
    slots = min(batch_size or workers, episodes)
    return max(1, min(workers, slots)), slots


def _death_cause(proc: mp.process.BaseProcess) -> str:
    code = proc.exitcode
    if code is None:
        return "stopped answering"
    if code < 0:
        try:
            sig = signal.Signals(-code)
        except ValueError:
            return f"killed by signal {-code}"
        hint = _SIGNAL_HINTS.get(sig)
        return f"killed by {sig.name}" + (f" ({hint})" if hint else "")
    return f"exited with status {code}"


def _frame_shape(protocol: Protocol, n_slots: int) -> tuple[int, ...]:
    return (n_slots, len(protocol.cameras), *protocol.render_shape, 3)


def _serve(conn: Connection, protocol: Protocol, shm_name: str, n_slots: int, egl_device: int) -> None:
    """Worker main: set up EGL for this process, then answer start/step/close messages."""
    # Ctrl-C reaches the whole process group; the parent alone decides, and closes the workers.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from libero_ivra.sim.rendering import check_egl, configure_headless

    configure_headless(egl_device=egl_device)
    try:
        check_egl()
    except UserError as e:
        try:
            conn.send(("failed", str(e)))
        except (BrokenPipeError, ConnectionResetError):
            pass  # the parent is gone; it created the frame block and its tracker frees it
        return
    from libero_ivra.run.pool import EnvSlot

    shm = SharedMemory(name=shm_name)
    frames_out = np.ndarray(_frame_shape(protocol, n_slots), dtype=np.uint8, buffer=shm.buf)
    slots = [EnvSlot(protocol) for _ in range(n_slots)]

    def put(local: int, frames) -> dict[str, np.ndarray] | None:
        """Images into the shared block; the robot state (a few floats) goes with the reply. None: not rendered."""
        if frames is None:
            return None
        for c, cam in enumerate(protocol.cameras):
            frames_out[local, c] = frames[cam]
        return {name: frames[name] for name in protocol.state}

    try:
        conn.send(("ready", os.getpid()))
        while True:
            op, payload = conn.recv()
            if op == "start":
                reply = {}
                for local, (key, observe, render_every_step, hard_reset) in payload.items():
                    slots[local].render_every_step, slots[local].hard_reset = render_every_step, hard_reset
                    res = slots[local].start(key, observe)
                    reply[local] = (res.instruction, res.first_frame_hash, res.error, put(local, res.frames), res.setup)
            elif op == "step":
                reply = {}
                for local, (action, observe) in payload.items():
                    res = slots[local].step(action, observe)
                    reply[local] = (res.done, res.error, put(local, res.frames))
            else:
                break
            conn.send(reply)
    except (BrokenPipeError, ConnectionResetError, EOFError):
        pass  # the parent stopped listening without a "close": it is gone (killed)
    finally:
        for slot in slots:
            slot.close()
        del frames_out
        shm.close()  # the block's name went when this worker was ready; the memory goes with the last map


class _Worker:
    """Parent-side handle of one worker process and its shared frame block."""

    def __init__(self, ctx, protocol: Protocol, index: int, n_slots: int, egl_device: int) -> None:
        self.index = index
        self.n_slots = n_slots
        self.egl_device = egl_device
        self._ctx = ctx
        self._protocol = protocol
        self._shape = _frame_shape(protocol, n_slots)
        self.shm: SharedMemory | None = None  # this generation's frame block
        self.frames: np.ndarray | None = None
        self.proc: mp.process.BaseProcess | None = None
        self.conn: Connection | None = None
        self.generation = 0  # which launch of this worker; an episode lives in one generation
        self.last_death = ""

    def launch(self) -> None:
        """Start the next generation, in a frame block of its own (a dead generation's block goes with it)."""
        self.free()
        self.shm = SharedMemory(create=True, size=int(np.prod(self._shape)))
        self.frames = np.ndarray(self._shape, dtype=np.uint8, buffer=self.shm.buf)
        self.generation += 1
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(
            target=_serve,
            args=(child, self._protocol, self.shm.name, self.n_slots, self.egl_device),
            name=f"libero-sim-{self.index}", daemon=True,
        )
        try:
            proc.start()
        except BaseException:
            parent.close()
            raise
        finally:
            child.close()
        self.proc, self.conn = proc, parent

    def await_ready(self) -> None:
        if not self.conn.poll(_READY_TIMEOUT_S):
            raise RuntimeError(f"simulator worker {self.index} did not start within {_READY_TIMEOUT_S:.0f} s")
        try:
            status, detail = self.conn.recv()
        except EOFError:
            self.proc.join(5)
            raise RuntimeError(f"simulator worker {self.index} died while starting: {_death_cause(self.proc)}") from None
        self._remove_name()  # a ready worker has mapped the block (a failed one never will): no name is needed
        if status == "failed":
            self.stop()
            raise UserError(detail)

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.conn is not None

    def bury(self, phase: str, silent_s: float | None = None) -> str:
        """Forget a dead worker (or kill one silent for ``silent_s``) and return the cause.

        The next start in one of its slots launches a new one."""
        if silent_s is not None:
            self.proc.kill()  # also ends a stopped (SIGSTOP) process
        self.proc.join(5)
        self.conn.close()
        self.conn = None
        cause = f"no answer within {silent_s:.0f} s, killed" if silent_s is not None else _death_cause(self.proc)
        self.last_death = f"simulator worker {self.index} (pid {self.proc.pid}) died during {phase}: {cause}"
        return self.last_death

    def stop(self) -> None:
        if self.conn is not None:
            try:
                self.conn.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
            self.conn.close()
            self.conn = None
        if self.proc is not None:
            self.proc.join(30)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join(5)
            self.proc = None

    def free(self) -> None:
        """Unmap the frame block, removing its name if it still has one (at once: an interrupted ``stop``
        must not leak it)."""
        if self.shm is None:
            return
        self.frames = None
        self.shm.close()
        self._remove_name()
        self.shm = None

    def _remove_name(self) -> None:
        """Remove the block's name from /dev/shm (and from the resource tracker); its memory stays mapped."""
        try:
            self.shm.unlink()
        except FileNotFoundError:  # removed already
            pass


class ProcessPool:
    """``n_slots`` env slots spread round-robin over ``n_workers`` simulator processes.

    Slot ``s`` lives in worker ``s % n_workers``; a worker with several slots steps them one
    after another. Worker ``i`` renders on ``egl_devices[i % len(egl_devices)]``, only the frames
    that will be read unless ``render_every_step`` is set; ``hard_reset`` starts every trial with
    LIBERO's hard reset instead of the fast one.
    """

    def __init__(self, protocol: Protocol, n_slots: int, n_workers: int | None = None,
                 egl_device_ids: list[int] | None = None, start_method: str = "spawn",
                 render_every_step: bool = False, hard_reset: bool = False) -> None:
        n_workers = n_workers or n_slots
        if not 1 <= n_workers <= n_slots:
            raise ValueError(f"need 1 <= workers <= slots, got {n_workers} workers for {n_slots} slots")
        self.n_slots = n_slots
        self.protocol = protocol
        self.render_every_step, self.hard_reset = render_every_step, hard_reset  # read by each start: settable between runs
        self._generation: dict[int, int] = {}  # slot -> worker generation its episode started in
        devices = egl_device_ids or egl_devices()
        ctx = mp.get_context(start_method)
        self._workers: list[_Worker] = []
        try:
            for i in range(n_workers):
                self._workers.append(_Worker(ctx, protocol, i, len(range(i, n_slots, n_workers)),
                                             devices[i % len(devices)]))
            for w in self._workers:
                w.launch()
            for w in self._workers:
                w.await_ready()
        except BaseException:
            self.close()
            raise

    def worker_pids(self) -> list[int | None]:
        return [w.proc.pid if w.alive else None for w in self._workers]

    def _place(self, slot: int) -> tuple[_Worker, int]:
        n = len(self._workers)
        return self._workers[slot % n], slot // n

    def _exchange(self, op: str, items: dict[int, object]) -> tuple[dict[int, dict], dict[int, str]]:
        """Send ``op`` to every worker concerned, then gather replies; dead or silent workers give a cause."""
        by_worker: dict[int, dict[int, object]] = {}
        for slot, item in items.items():
            w, local = self._place(slot)
            by_worker.setdefault(w.index, {})[local] = item
        replies: dict[int, dict] = {}
        dead: dict[int, str] = {}
        waiting: dict[int, _Worker] = {}
        allowed = {i: call_deadline_s(op, len(payload)) for i, payload in by_worker.items()}
        sent = time.monotonic()
        for i, payload in by_worker.items():
            w = self._workers[i]
            try:
                w.conn.send((op, payload))
                waiting[i] = w
            except (BrokenPipeError, OSError):
                dead[i] = w.bury(op)
        while waiting:
            left = min(allowed[i] for i in waiting) - (time.monotonic() - sent)
            ready = set(wait([w.conn for w in waiting.values()] + [w.proc.sentinel for w in waiting.values()],
                             timeout=max(0.0, left)))
            for i, w in list(waiting.items()):
                if not {w.conn, w.proc.sentinel} & ready and time.monotonic() - sent >= allowed[i]:
                    dead[i] = w.bury(op, silent_s=allowed[i])
                    del waiting[i]
                    continue
                if w.conn in ready or w.proc.sentinel in ready:
                    try:
                        if w.conn.poll():
                            replies[i] = w.conn.recv()
                            del waiting[i]
                            continue
                    except (EOFError, OSError):
                        pass
                    if w.proc.sentinel in ready or not w.proc.is_alive():
                        dead[i] = w.bury(op)
                        del waiting[i]
        return replies, dead

    def _frames(self, slot: int, state: dict[str, np.ndarray] | None) -> dict[str, np.ndarray] | None:
        """A slot's rendered images from the shared block and the state that came with the reply (None: not rendered)."""
        if state is None:
            return None
        w, local = self._place(slot)
        return {**{cam: w.frames[local, c].copy() for c, cam in enumerate(self.protocol.cameras)}, **state}

    def start(self, assignments: dict[int, EpisodeKey], observe: Collection[int]) -> dict[int, StartResult]:
        for slot in assignments:
            w, _ = self._place(slot)
            if not w.alive:
                w.launch()
                w.await_ready()
        replies, dead = self._exchange("start", {s: (key, s in observe, self.render_every_step, self.hard_reset)
                                                 for s, key in assignments.items()})
        out = {}
        for slot in assignments:
            w, local = self._place(slot)
            if w.index in dead:
                out[slot] = StartResult(None, "", None, dead[w.index], lost=True)
                continue
            instruction, first, error, state, setup = replies[w.index][local]
            self._generation[slot] = w.generation
            out[slot] = StartResult(self._frames(slot, state), instruction, first, error, setup=setup)
        return out

    def step(self, actions: dict[int, np.ndarray], observe: Collection[int]) -> dict[int, StepResult]:
        out = {}
        live = {}
        for slot, action in actions.items():
            w, _ = self._place(slot)
            if w.alive and self._generation.get(slot) == w.generation:
                live[slot] = (np.asarray(action, dtype=np.float64), slot in observe)
            else:  # its worker died while serving another slot (or was replaced since)
                out[slot] = StepResult(None, False, w.last_death, lost=True)
        replies, dead = self._exchange("step", live)
        for slot in live:
            w, local = self._place(slot)
            if w.index in dead:
                out[slot] = StepResult(None, False, dead[w.index], lost=True)
                continue
            done, error, state = replies[w.index][local]
            out[slot] = StepResult(self._frames(slot, state), done, error)
        return out

    def close(self) -> None:
        """Stop every worker, then free every frame block, even when an interrupt cuts the stopping short."""
        try:
            for w in self._workers:
                w.stop()
        finally:
            for w in self._workers:
                w.free()

    def __enter__(self) -> "ProcessPool":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
