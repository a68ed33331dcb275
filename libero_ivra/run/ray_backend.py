"""The Ray backend: episode keys sharded over actors, each with its own policy and simulator workers.

Each actor owns one GPU (``num_gpus=1``; none on CPU-only clusters), builds the policy in its
own process and runs its shard through the same scheduler and simulator worker processes as a
local run, so the results do not depend on the backend. Finished episodes wait in the actor
until the driver collects them; the driver is the only writer of the store (and of the video
files, which travel back as bytes, so the output folder need not be shared between nodes).
Resume works as for a local run: only the keys the store lacks are sharded.

Which cluster: without an address, always a private cluster started for this run and stopped
with it, never one that ``RAY_ADDRESS`` or ``/tmp/ray/ray_current_cluster`` names; an existing
cluster only when ``--ray-address`` names it (``auto``: the one Ray finds on this machine). The
private cluster listens on 127.0.0.1 only (GCS, raylet, object manager, dashboard agent): an
unauthenticated Ray endpoint on a network interface lets anyone who reaches it run code
(CVE-2023-48022). Joining a given cluster has a deadline: a helper process connects first, so
that Ctrl-C, SIGTERM and the deadline reach this process while Ray waits inside its own code.

An actor that dies loses only the episodes it had not handed over yet; the driver commits
everything that arrived, finishes the other shards, and then stops with one line, so that
running the same command again resumes with exactly the missing episodes.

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
import sys
import subprocess
import tempfile
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from libero_ivra.errors import Stopped, UserError
from libero_ivra.options import ExecutionOptions
from libero_ivra.spec import EpisodeKey, RunSpec
from libero_ivra.store import EpisodeRecord

_POLL_S = 0.5  # how often the driver collects finished episodes
_TCP_TIMEOUT_S = 5.0  # a given address must accept a TCP connection this fast
CONNECT_DEADLINE_S = 120.0  # for a helper process to join a given cluster (Ray's import alone takes seconds)
#: Set to "0" before Ray is imported, this makes Ray take 127.0.0.1 as this node's address (the
#: setting Ray uses on macOS and Windows, ``ray._private.services.get_node_ip_address``), so every
#: process of the private cluster binds to the loopback interface.
LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


class Cluster:
    """A connection to a Ray cluster (an existing one, or a private one started for this run)."""

    def __init__(self, ray_module, address: str | None) -> None:
        self.ray = ray_module
        self.address = address

    def resources(self) -> tuple[int, int, int]:
        """``(cpus, gpus, alive nodes)`` of the whole cluster."""
        res = self.ray.cluster_resources()
        nodes = sum(1 for n in self.ray.nodes() if n.get("Alive"))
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


def _import_ray(private: bool):
    if private and "ray" not in sys.modules:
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
    ray = _import_ray(private)
    kwargs = {"log_to_driver": False, "logging_level": logging.ERROR}
    if private:
        # "local": a new cluster even when RAY_ADDRESS or /tmp/ray/ray_current_cluster names another.
        kwargs.update(address="local", include_dashboard=False, dashboard_host="127.0.0.1")
    else:
        _probe(address)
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


class ShardActor:
    """Runs one shard of episode keys; the driver collects finished episodes with :meth:`take`.

    ``run`` and ``take`` are served by two threads of the same actor (``max_concurrency=2``).
    """

    def __init__(self, spec: RunSpec, options: ExecutionOptions, video_folder: str) -> None:
        self._spec = spec
        self._options = options
        self._video_folder = video_folder
        self._done: list[tuple[EpisodeRecord, bytes | None]] = []
        self._lock = threading.Lock()

    def run(self, keys: list[EpisodeKey]) -> dict[str, float]:
        from libero_ivra.policies import build_policy
        from libero_ivra.run.scheduler import evaluate
        from libero_ivra.run.workers import ProcessPool, layout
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
            with self._lock:
                self._done.append((rec, clip))

        options = self._options
        processes, slots = layout(options.n_workers, options.batch_size, len(keys))
        try:
            with ProcessPool(protocol, n_slots=slots, n_workers=processes,
                             render_every_step=options.render_every_step, hard_reset=options.hard_reset) as pool:
                policy = build_policy(spec, options)
                try:
                    recorder = VideoRecorder.for_run(scratch, self._video_folder, options.video, protocol)
                    stats = evaluate(pool, policy, keys, max_steps=spec.max_steps, base_seed=spec.seed,
                                     on_episode=keep, recorder=recorder)
                finally:
                    policy.close()
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
        return {"wall_s": stats.wall_s, "policy_s": stats.policy_s, "sim_s": stats.sim_s}

    def take(self) -> list[tuple[EpisodeRecord, bytes | None]]:
        with self._lock:
            done, self._done = self._done, []
        return done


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


def run_sharded(
    cluster: Cluster,
    spec: RunSpec,
    options: ExecutionOptions,
    keys: list[EpisodeKey],
    commit: Callable[[EpisodeRecord], None],
    *,
    out: Path,
    video_folder: str,
) -> None:
    """Shard ``keys`` round-robin over actors and commit every episode they finish, as it arrives."""
    ray = cluster.ray
    n, per_actor, gpus = _plan_actors(cluster, len(keys), options.ray_actors, options.n_workers)
    remote = ray.remote(ShardActor).options(num_cpus=per_actor, num_gpus=gpus, max_concurrency=2)
    per_actor_options = dataclasses.replace(options, workers=per_actor)
    handles = [remote.remote(spec, per_actor_options, video_folder) for _ in range(n)]
    shards = [keys[i::n] for i in range(n)]
    running = {h.run.remote(shard): (i, h) for i, (h, shard) in enumerate(zip(handles, shards))}
    committed: set[EpisodeKey] = set()

    def collect(handle) -> None:
        for rec, clip in ray.get(handle.take.remote()):
            if clip is not None:
                path = out / rec.video_path
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(clip)
            commit(rec)
            committed.add(rec.key)

    with _interrupts_through_ray():
        failures = _collect_all(ray, running, shards, collect, committed)
    if failures:  # the runner adds what is stored: the same command resumes with exactly the missing episodes
        raise UserError(f"Ray actor{'s' if len(failures) > 1 else ''} failed ({'; '.join(failures)})")


def _collect_all(ray, running: dict, shards: list[list[EpisodeKey]], collect: Callable,
                 committed: set[EpisodeKey]) -> list[str]:
    """Commit what every actor finishes until all are done; returns a line per lost actor."""
    failures = []
    while running:
        finished, _ = ray.wait(list(running), num_returns=1, timeout=_POLL_S)
        for _, handle in running.values():
            try:
                collect(handle)
            except ray.exceptions.RayActorError:
                pass  # reported through its run() result below
        for ref in finished:
            i, handle = running.pop(ref)
            try:
                ray.get(ref)
                collect(handle)
            except ray.exceptions.RayTaskError as e:
                if isinstance(e.cause, UserError):  # e.g. a set-up failure: every actor would meet it
                    raise UserError(str(e.cause)) from None
                failures.append(_failure(i, e, shards[i], committed))
            except ray.exceptions.RayError as e:
                failures.append(_failure(i, e, shards[i], committed))
    return failures


def _failure(shard: int, error: Exception, keys: list[EpisodeKey], committed: set[EpisodeKey]) -> str:
    """One line on a lost actor: what Ray says (its first line) and how many of its episodes are missing."""
    missing = sum(k not in committed for k in keys)
    reason = str(error).strip().splitlines()[0].rstrip(".")
    return f"shard {shard}: {reason}, {missing} episode{'s' if missing != 1 else ''} not run"
