"""The Ray backend: actors pull episode keys from the driver's queue, each with its own policy and simulator workers.

Each actor owns one GPU (``num_gpus=1``; none on CPU-only clusters), builds the policy in its
own process and runs its keys through the same scheduler and simulator worker processes as a
local run, so the results do not depend on the backend or on which actor ran a key (seeds,
layouts and flow noise all come from the episode key).

**Pull, not push.** The driver holds one queue of the keys still to run. An actor asks for keys
as its env slots free up and holds about as many as it has slots (``--batch-size``), so a faster
actor takes more keys and a slow one never holds the run to its pace. The driver and an actor
talk through one outstanding ``exchange`` call at a time: the driver hands over keys, the actor
answers as soon as episodes have ended (or it has room and the queue has keys), with those
episodes and how many keys it wants. Finished episodes travel back with the answer; the driver
is the only writer of the store (and of the video files, which travel back as bytes, so the
output folder need not be shared between nodes), and records which node ran each episode.
Resume works as for a local run: only the keys the store lacks are queued.

**Losses are absorbed.** An actor that dies (its process, or its node) loses only the keys it
held: they go back to the head of the queue and run on the surviving actors, and a replacement
actor is asked for, which Ray starts when the cluster has room again. A key is run again at most
``MAX_RETRIES`` times after losses; after that it is stored as an error naming the node and the
exit cause, and the command exits 3 as for any error episode. The run finishes as long as one
actor lives; when none is left and no replacement starts within ``REPLACEMENT_WAIT_S``, it
stops with one line, and the same command resumes with exactly the missing episodes. The
actors belong to the driver's Ray job: a driver killed with SIGKILL takes them with it (and
their simulator workers notice their parent's death), leaving the store as committed.

Which cluster: without an address, always a private cluster started for this run and stopped
with it, never one that ``RAY_ADDRESS`` or ``/tmp/ray/ray_current_cluster`` names; an existing
cluster only when ``--ray-address`` names it (``auto``: the one Ray finds on this machine). The
private cluster listens on 127.0.0.1 only (GCS, raylet, object manager, dashboard agent): an
unauthenticated Ray endpoint on a network interface lets anyone who reaches it run code
(CVE-2023-48022). A given loopback address (a cluster bound to 127.0.0.1 on this host) is joined
as such: Ray would otherwise replace 127.0.0.1 by the machine's network address and wait for a
GCS and a raylet there. Joining a given cluster has a deadline: a helper process connects first,
so that Ctrl-C, SIGTERM and the deadline reach this process while Ray waits inside its own code.

Needs the optional extra ``libero-ivra[ray]``.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from libero_ivra.errors import Stopped, UserError
from libero_ivra.options import ExecutionOptions
from libero_ivra.spec import EpisodeKey, RunSpec
from libero_ivra.store import EpisodeRecord, Node

_TCP_TIMEOUT_S = 5.0  # a given address must accept a TCP connection this fast
CONNECT_DEADLINE_S = 120.0  # for a helper process to join a given cluster (Ray's import alone takes seconds)
#: Set to "0" before Ray is imported, this makes Ray take 127.0.0.1 as this node's address (the
#: setting Ray uses on macOS and Windows, ``ray._private.services.get_node_ip_address``), so every
#: process of the private cluster binds to the loopback interface, and a given 127.0.0.1 address
#: is not rewritten to the machine's network address (``services.canonicalize_bootstrap_address``).
LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
#: Runs of a key after the first that losses of actors may cost (as for a local simulator worker).
MAX_RETRIES = 2
#: With every actor lost, how long the driver waits for a replacement to start before it stops.
REPLACEMENT_WAIT_S = 60.0
_EXCHANGE_S = 10.0  # longest an exchange call waits for something to report
_CLOSE_S = 60.0  # for actors to close their simulator workers and policy at the end


class Cluster:
    """A connection to a Ray cluster (an existing one, or a private one started for this run)."""

    def __init__(self, ray_module, address: str | None) -> None:
        self.ray = ray_module
        self.address = address

    def resources(self) -> tuple[int, int, int]:
        """``(cpus, gpus, alive nodes that have CPUs)`` of the whole cluster (a head kept free of work is not counted)."""
        res = self.ray.cluster_resources()
        nodes = sum(1 for n in self.ray.nodes() if n.get("Alive") and n.get("Resources", {}).get("CPU", 0) > 0)
        return int(res.get("CPU", 0)), int(res.get("GPU", 0)), max(1, nodes)

    def shutdown(self) -> None:
        """Disconnect; a private cluster started by :func:`connect` stops with it."""
        self.ray.shutdown()


def _host_port(address: str) -> tuple[str, int] | None:
    text = address.removeprefix("ray://")
    if "://" in text:  # another scheme (http://...): not a Ray address
        return None
    host, sep, port = text.rpartition(":")
    if not sep or not (port.isascii() and port.isdigit()) or not host:
        return None
    return host.strip("[]"), int(port)


def _resolve_auto() -> tuple[str, str] | None:
    """What ``auto`` joins, as Ray finds it (``services.get_ray_address_from_environment``): a
    non-empty ``RAY_ADDRESS``, else the address ``ray start`` left in ``ray_current_cluster``;
    with where it came from. None when neither names one (Ray then looks for a local cluster)."""
    env = os.environ.get("RAY_ADDRESS", "")
    if env and env != "auto":
        return env, "RAY_ADDRESS"
    tmp = os.environ.get("RAY_TMPDIR") or os.environ.get("TMPDIR") or "/tmp"
    try:
        bootstrap = (Path(tmp) / "ray" / "ray_current_cluster").read_text().strip()
    except OSError:
        return None
    return (bootstrap, "ray_current_cluster") if bootstrap else None


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def _import_ray(loopback: bool):
    """Ray, imported with ``LOOPBACK_ENV`` set first when this process's node is to be 127.0.0.1."""
    if loopback and "ray" not in sys.modules:
        os.environ[LOOPBACK_ENV] = "0"
    try:
        import ray
    except ImportError:
        raise UserError("the Ray backend needs the optional extra: pip install 'libero-ivra[ray]'") from None
    return ray


def connect(address: str | None) -> Cluster:
    """Join the cluster at ``address`` (``host:port``, ``ray://host:port`` or ``auto``), else start a private one.

    An address that does not accept a TCP connection is refused at once; one that does must let
    a helper process connect within ``CONNECT_DEADLINE_S`` (``_probe``) before this process joins.
    """
    resolved = _resolve_auto() if address == "auto" else (address, "") if address is not None else None
    if resolved is not None:  # ``auto`` is probed as what it resolves to, as a given address is
        given, origin = resolved
        via = f" (--ray-address auto, from {origin})" if origin else ""
        target = _host_port(given)
        if target is None:
            raise UserError(f"Ray address must be host:port, ray://host:port or auto, got {given!r}{via}")
        try:
            socket.create_connection(target, timeout=_TCP_TIMEOUT_S).close()
        except OSError as e:
            raise UserError(f"cannot reach the Ray cluster at {given}{via}: {e.strerror or e}") from None
    private = address is None
    loopback = private or (address != "auto" and _is_loopback(_host_port(address)[0]))
    ray = _import_ray(loopback)
    if loopback and not private and not _is_loopback(ray.util.get_node_ip_address()):
        # Ray would rewrite 127.0.0.1 to this machine's network address and wait there until the deadline.
        raise UserError(f"cannot join the cluster at {address}: Ray was imported before libero_ivra could make it "
                        f"keep 127.0.0.1; set {LOOPBACK_ENV}=0 before importing Ray, or give the head's network address")
    kwargs = {"log_to_driver": False, "logging_level": logging.ERROR}
    if private:
        # "local": a new cluster even when RAY_ADDRESS or /tmp/ray/ray_current_cluster names another.
        kwargs.update(address="local", include_dashboard=False, dashboard_host="127.0.0.1")
    else:
        _probe(address)  # inherits LOOPBACK_ENV for a loopback address
        # The cluster runs this exact code, the version the run's fingerprint names.
        import libero_ivra

        kwargs.update(address=address, runtime_env={"py_modules": [libero_ivra]})
    _init(ray, address or "a new private local instance", kwargs)
    if private:
        gcs = ray.get_runtime_context().gcs_address
        if not _is_loopback((_host_port(gcs) or (gcs, 0))[0]):
            ray.shutdown()  # Ray was imported before LOOPBACK_ENV could take effect: refuse to listen wider
            raise RuntimeError(f"the private Ray cluster listens on {gcs}, not on 127.0.0.1; import ray only "
                               f"through libero_ivra.run.ray_backend, or set {LOOPBACK_ENV}=0 before importing it")
    return Cluster(ray, address)


_PROBE = """
import logging, sys
import ray
try:
    ray.init(address=sys.argv[1], log_to_driver=False, logging_level=logging.ERROR)
except Exception as e:
    print(str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__)
    sys.exit(1)
ray.shutdown()
"""


def _probe(address: str) -> None:
    """Connect to ``address`` once from a helper process, which gets ``CONNECT_DEADLINE_S``.

    While Ray connects it blocks inside its own code, where neither a deadline nor Ctrl-C reaches
    it (an unresponsive cluster kept the process for minutes, deaf to SIGINT and SIGTERM). The
    helper takes that wait instead: this process waits on it, interruptible, and kills it at the
    deadline or on an interrupt, and joins only a cluster that has just answered.
    """
    helper = subprocess.Popen([sys.executable, "-c", _PROBE, address], stdout=subprocess.PIPE,
                              stderr=subprocess.DEVNULL, text=True, start_new_session=True)
    try:
        said, _ = helper.communicate(timeout=CONNECT_DEADLINE_S)
    except subprocess.TimeoutExpired:
        raise UserError(f"cannot connect to the Ray cluster at {address}: no answer within "
                        f"{CONNECT_DEADLINE_S:.0f} s") from None
    finally:
        if helper.poll() is None:
            os.killpg(helper.pid, signal.SIGKILL)
            helper.wait()
    if helper.returncode:
        reason = said.strip().splitlines()[-1] if said.strip() else f"exit status {helper.returncode}"
        raise UserError(f"cannot connect to the Ray cluster at {address}: {reason}")


@contextmanager
def _interrupts_through_ray() -> Iterator[None]:
    """Let an interrupt out of a Ray call as the ``Stopped`` it is.

    Inside its blocking calls Ray runs this process's signal handlers, and wraps what they raise
    (our ``Stopped``) in a ``SystemError`` whose cause it is.
    """
    try:
        yield
    except SystemError as e:
        if isinstance(e.__cause__, (Stopped, KeyboardInterrupt)):
            raise e.__cause__ from None
        raise


def _init(ray, where: str, kwargs: dict) -> None:
    """``ray.init(**kwargs)``, with this command's SIGINT and SIGTERM handlers kept.

    ``ray.init`` replaces the SIGTERM handler with one that exits at once; a SIGTERM during the
    call is turned back into the interrupt it is, and the handlers are restored after it.
    """
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with _interrupts_through_ray():
            ray.init(**kwargs)
    except SystemExit as e:
        if e.code == signal.SIGTERM:
            raise Stopped(signal.SIGTERM) from None
        raise
    except (ConnectionError, RuntimeError, ValueError) as e:
        raise UserError(f"cannot connect to the Ray cluster at {where}: "
                        f"{str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
    finally:
        for s, handler in handlers.items():
            signal.signal(s, handler)




class _Inbox:
    """An actor's keys in hand and its finished episodes, shared by its ``run`` and ``exchange`` threads.

    It is the ``KeyFeed`` of the actor's episode loop (``take``), and what the driver's calls
    fill and empty (``exchange``, ``wake``, ``close``).
    """

    def __init__(self, slots: int) -> None:
        self.slots = slots
        self._cond = threading.Condition()
        self._keys: deque[EpisodeKey] = deque()
        self._held = 0  # keys given and not yet handed back as episodes
        self._done: list[tuple[EpisodeRecord, bytes | None]] = []
        self._closed = self._woken = self._ended = False

    def take(self, n: int, wait: bool) -> list[EpisodeKey] | None:
        with self._cond:
            while wait and not self._keys and not self._closed:
                self._cond.wait()
            if not self._keys and self._closed:
                return None
            return [self._keys.popleft() for _ in range(min(n, len(self._keys)))]

    def finished(self, rec: EpisodeRecord, clip: bytes | None) -> None:
        with self._cond:
            self._done.append((rec, clip))
            self._cond.notify_all()

    def exchange(self, keys: list[EpisodeKey], more: bool, timeout: float) -> tuple[list, int]:
        """Add ``keys``; answer with the episodes finished and the keys wanted, once there is something to say.

        That is: episodes have finished, or (``more``: the driver's queue has keys) there is room,
        or the driver woke this call, or the loop ended, or ``timeout`` passed.
        """
        deadline = time.monotonic() + timeout
        with self._cond:
            self._keys.extend(keys)
            self._held += len(keys)
            self._cond.notify_all()
            while not (self._done or self._woken or self._ended or (more and self._held < self.slots)):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
            done, self._done, self._woken = self._done, [], False
            self._held -= len(done)
            return done, max(0, self.slots - self._held)

    def wake(self) -> None:
        with self._cond:
            self._woken = True
            self._cond.notify_all()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def end(self) -> None:
        with self._cond:
            self._ended = True
            self._cond.notify_all()


class PullActor:
    """Runs the episode keys the driver hands it (``exchange``) through one episode loop (``run``).

    ``run``, ``exchange`` and ``wake``/``close`` are served by three threads of the actor
    (``max_concurrency=3``).
    """

    def __init__(self, spec: RunSpec, options: ExecutionOptions, video_folder: str, n_keys: int) -> None:
        from libero_ivra.run.workers import layout

        self._spec = spec
        self._options = options
        self._video_folder = video_folder
        self._processes, slots = layout(options.n_workers, options.batch_size, n_keys)
        self._inbox = _Inbox(slots)

    def node(self) -> Node:
        """Where this actor runs."""
        import ray

        return Node(ray.get_runtime_context().get_node_id(), ray.util.get_node_ip_address(), socket.gethostname())

    def run(self) -> dict[str, float]:
        from libero_ivra.policies import build_policy
        from libero_ivra.run.scheduler import evaluate
        from libero_ivra.run.workers import ProcessPool
        from libero_ivra.video import VideoRecorder

        spec = self._spec
        protocol = spec.preset.protocol
        scratch = Path(tempfile.mkdtemp(prefix="libero-ivra-video-"))

        def keep(rec: EpisodeRecord) -> None:
            clip = None
            if rec.video_path is not None:
                path = scratch / rec.video_path
                clip = path.read_bytes()
                path.unlink()
            self._inbox.finished(rec, clip)

        options = self._options
        try:
            with ProcessPool(protocol, n_slots=self._inbox.slots, n_workers=self._processes,
                             render_every_step=options.render_every_step, hard_reset=options.hard_reset) as pool:
                policy = build_policy(spec, options)
                try:
                    recorder = VideoRecorder.for_run(scratch, self._video_folder, options.video, protocol)
                    stats = evaluate(pool, policy, self._inbox, max_steps=spec.max_steps, base_seed=spec.seed,
                                     on_episode=keep, recorder=recorder)
                finally:
                    policy.close()
        finally:
            self._inbox.end()
            shutil.rmtree(scratch, ignore_errors=True)
        return {"wall_s": stats.wall_s, "policy_s": stats.policy_s, "sim_s": stats.sim_s}

    def exchange(self, keys: list[EpisodeKey], more: bool) -> tuple[list[tuple[EpisodeRecord, bytes | None]], int]:
        return self._inbox.exchange(keys, more, _EXCHANGE_S)

    def wake(self) -> None:
        self._inbox.wake()

    def close(self) -> None:
        self._inbox.close()


def _plan_actors(cluster: Cluster, n_keys: int, actors: int | None, workers: int | None) -> tuple[int, int, int]:
    """``(actors, simulator workers per actor, GPUs per actor)`` that fit the cluster."""
    cpus, gpus, nodes = cluster.resources()
    n = actors or (gpus or nodes)
    if gpus and n > gpus:
        raise UserError(f"{n} Ray actors need {n} GPUs (one each); the cluster has {gpus}")
    n = max(1, min(n, n_keys))
    per_actor = workers or max(1, cpus // n)
    if n * per_actor > cpus:
        raise UserError(f"{n} Ray actors with {per_actor} simulator workers each need {n * per_actor} CPUs; "
                        f"the cluster has {cpus}")
    return n, per_actor, 1 if gpus else 0


#: The lines of Ray's actor-death message that only describe the actor (the cause follows them).
_ACTOR_FIELDS = {"class_name", "actor_id", "pid", "name", "namespace", "ip"}


def exit_cause(error: Exception) -> str:
    """What Ray says about why an actor died, in one line, without the actor's own description."""
    text = getattr(error, "error_msg", None) or str(error) or type(error).__name__
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    cause = [line for line in lines[1:] if line.split(":", 1)[0] not in _ACTOR_FIELDS]
    return "; ".join(line.rstrip(".") for line in (cause or lines[:1]))


@dataclasses.dataclass(eq=False)
class _Actor:
    handle: object
    node: Node | None = None  # known once the actor has answered: it is live from then on
    held: dict[EpisodeKey, None] = dataclasses.field(default_factory=dict)  # keys handed over, in order

    def where(self) -> str:
        n = self.node
        return f"node {n.node_id} ({n.ip}, {n.host})" if n else "a Ray actor that had not started"


def run_pulled(
    cluster: Cluster,
    spec: RunSpec,
    options: ExecutionOptions,
    keys: list[EpisodeKey],
    commit: Callable[[EpisodeRecord], None],
    *,
    out: Path,
    video_folder: str,
) -> None:
    """Run ``keys`` on actors that pull them from one queue; commit every episode as it arrives."""
    ray = cluster.ray
    n, per_actor, gpus = _plan_actors(cluster, len(keys), options.ray_actors, options.n_workers)
    remote = ray.remote(PullActor).options(num_cpus=per_actor, num_gpus=gpus, max_concurrency=3,
                                           max_restarts=0, max_task_retries=0)
    per_actor_options = dataclasses.replace(options, workers=per_actor)
    driver = _Driver(ray, lambda: remote.remote(spec, per_actor_options, video_folder, len(keys)),
                     keys, spec.seed, commit, out)
    with _interrupts_through_ray():
        driver.drive(n)


class _Driver:
    """The queue of keys, the actors that pull them, and what happens when one is lost."""

    def __init__(self, ray, new_actor: Callable[[], object], keys: list[EpisodeKey], base_seed: int,
                 commit: Callable[[EpisodeRecord], None], out: Path) -> None:
        self.ray = ray
        self._new_actor = new_actor
        self.queue: deque[EpisodeKey] = deque(keys)
        self._base_seed = base_seed
        self._commit = commit
        self._out = out
        self.actors: list[_Actor] = []
        self._calls: dict[object, tuple[_Actor, str]] = {}  # outstanding ref -> (actor, "node" | "exchange" | "run")
        self._losses: dict[EpisodeKey, int] = {}
        self._lost: list[str] = []  # one line per lost actor
        self._all_lost_at: float | None = None

    # -- the loop --------------------------------------------------------------------------

    def drive(self, n: int) -> None:
        """``run(n)``, then let the actors go: closed cleanly when every key is done, killed otherwise."""
        try:
            self.run(n)
        except BaseException:
            self.stop(clean=False)
            raise
        self.stop(clean=True)

    def run(self, n: int) -> None:
        for _ in range(n):
            self._start_actor()
        while self.queue or any(a.held for a in self.actors):
            self._check_alive()
            ready, _ = self.ray.wait(list(self._calls), num_returns=1, timeout=1.0)
            for ref in ready:
                actor, kind = self._calls.pop(ref)
                try:
                    value = self.ray.get(ref)
                except self.ray.exceptions.RayTaskError as e:
                    if isinstance(e.cause, UserError):  # e.g. a set-up failure: every actor would meet it
                        raise UserError(str(e.cause)) from None
                    raise
                except self.ray.exceptions.RayError as e:  # the actor, or its node, died
                    self._lose(actor, e)
                    continue
                if kind == "node":
                    actor.node = value
                    self._all_lost_at = None
                    self._calls[actor.handle.run.remote()] = (actor, "run")
                    self._exchange(actor, 0)
                elif kind == "exchange":
                    self._receive(actor, *value)
                # a "run" that returns before the end is the loop of an actor that was closed: nothing to do

    def _exchange(self, actor: _Actor, want: int) -> None:
        give = [self.queue.popleft() for _ in range(min(want, len(self.queue)))]
        actor.held.update(dict.fromkeys(give))
        self._calls[actor.handle.exchange.remote(give, bool(self.queue))] = (actor, "exchange")

    def _receive(self, actor: _Actor, done: list[tuple[EpisodeRecord, bytes | None]], want: int) -> None:
        for rec, clip in done:
            actor.held.pop(rec.key, None)
            if clip is not None:
                path = self._out / rec.video_path
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(clip)
            self._commit(dataclasses.replace(rec, node=actor.node))
        self._exchange(actor, want)

    def _start_actor(self) -> None:
        actor = _Actor(self._new_actor())
        self.actors.append(actor)
        self._calls[actor.handle.node.remote()] = (actor, "node")

    # -- losses ----------------------------------------------------------------------------

    def _lose(self, actor: _Actor, error: Exception) -> None:
        """Put the lost actor's keys back at the head of the queue (or store them as errors), ask for a replacement."""
        if actor not in self.actors:
            return  # its other outstanding call told us already
        self.actors.remove(actor)
        for ref in [r for r, (a, _) in self._calls.items() if a is actor]:
            del self._calls[ref]
        cause = f"Ray actor on {actor.where()} lost: {exit_cause(error)}"
        self._lost.append(cause)
        back = []
        for key in actor.held:
            tries = self._losses[key] = self._losses.get(key, 0) + 1
            if tries > MAX_RETRIES:
                self._commit(EpisodeRecord(key, False, 0, 0.0, f"{cause} (gave up after {tries} attempts)",
                                           key.seed(self._base_seed), np.zeros((0, 7)), node=actor.node))
            else:
                back.append(key)
        self.queue.extendleft(reversed(back))
        if actor.node is not None:  # one that never started would not start as a replacement either
            self._start_actor()
        if back:
            for other in self.actors:
                if other.node is not None:
                    other.handle.wake.remote()

    def _check_alive(self) -> None:
        """Stop with one line when every actor is lost and no replacement has started within the wait."""
        if any(a.node is not None for a in self.actors) or not self._lost:
            self._all_lost_at = None
            return
        now = time.monotonic()
        if self._all_lost_at is None:
            self._all_lost_at = now
        if not self.actors or now - self._all_lost_at > REPLACEMENT_WAIT_S:
            left = len(self.queue) + sum(len(a.held) for a in self.actors)
            raise UserError(f"every Ray actor was lost and none could be started again within "
                            f"{REPLACEMENT_WAIT_S:.0f} s ({self._lost[-1]}), {left} episode{'s' if left != 1 else ''} "
                            "not run")

    def stop(self, clean: bool) -> None:
        """Let every actor go; ``clean`` (all keys done, the actors idle): close their loops first.

        Otherwise (an interrupt, an error) they are killed at once: their simulator workers
        notice their parent's death, close their envs and exit.
        """
        runs = [r for r, (_, kind) in self._calls.items() if kind == "run"]
        if clean and runs:
            for actor in self.actors:
                if actor.node is not None:
                    actor.handle.close.remote()
            try:
                self.ray.wait(runs, num_returns=len(runs), timeout=_CLOSE_S)
            except Exception:  # noqa: BLE001 - a lost actor is let go below all the same
                pass
        for actor in self.actors:
            try:
                self.ray.kill(actor.handle)
            except Exception:  # noqa: BLE001 - already gone
                pass
        self.actors.clear()
        self._calls.clear()
