"""The Ray backend: episode keys sharded over actors, each with its own policy and simulator workers.

Each actor owns one GPU (``num_gpus=1``; none on CPU-only clusters), builds the policy in its
own process and runs its shard through the same scheduler and simulator worker processes as a
local run, so the results do not depend on the backend. Finished episodes wait in the actor
until the driver collects them; the driver is the only writer of the store (and of the video
files, which travel back as bytes, so the output folder need not be shared between nodes).
Resume works as for a local run: only the keys the store lacks are sharded.

An actor that dies loses only the episodes it had not handed over yet; the driver commits
everything that arrived, finishes the other shards, and then fails, so that running the same
command again resumes with exactly the missing episodes.

Needs the optional extra ``libero-ivra[ray]``.
"""

from __future__ import annotations

import dataclasses
import shutil
import socket
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

from libero_ivra.errors import UserError
from libero_ivra.options import ExecutionOptions
from libero_ivra.spec import EpisodeKey, RunSpec
from libero_ivra.store import EpisodeRecord

_POLL_S = 0.5  # how often the driver collects finished episodes
_CONNECT_TIMEOUT_S = 5.0


class Cluster:
    """A connection to a Ray cluster (an existing one, or a local one started for this run)."""

    def __init__(self, ray_module, address: str | None) -> None:
        self.ray = ray_module
        self.address = address

    def resources(self) -> tuple[int, int, int]:
        """``(cpus, gpus, alive nodes)`` of the whole cluster."""
        res = self.ray.cluster_resources()
        nodes = sum(1 for n in self.ray.nodes() if n.get("Alive"))
        return int(res.get("CPU", 0)), int(res.get("GPU", 0)), max(1, nodes)

    def shutdown(self) -> None:
        """Disconnect; a local cluster started by :func:`connect` stops with it."""
        self.ray.shutdown()


def _host_port(address: str) -> tuple[str, int] | None:
    text = address.removeprefix("ray://")
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not host:
        return None
    return host.strip("[]"), int(port)


def connect(address: str | None) -> Cluster:
    """Join the cluster at ``address`` (``host:port``, ``ray://host:port`` or ``auto``), else start a local one.

    An address that does not answer is refused before Ray is asked, because Ray itself keeps
    retrying for a long time.
    """
    try:
        import ray
    except ImportError:
        raise UserError("the Ray backend needs the optional extra: pip install 'libero-ivra[ray]'") from None
    if address is not None and address != "auto":
        target = _host_port(address)
        if target is None:
            raise UserError(f"Ray address must be host:port, ray://host:port or auto, got {address!r}")
        try:
            socket.create_connection(target, timeout=_CONNECT_TIMEOUT_S).close()
        except OSError as e:
            raise UserError(f"cannot reach the Ray cluster at {address}: {e.strerror or e}") from None
    kwargs = {"log_to_driver": False}
    if address is None:
        kwargs["include_dashboard"] = False
    else:
        # The cluster runs this exact code, the version the run's fingerprint names.
        import libero_ivra

        kwargs["runtime_env"] = {"py_modules": [libero_ivra]}
    try:
        ray.init(address=address, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as e:
        raise UserError(f"cannot connect to the Ray cluster at {address or 'a new local instance'}: "
                        f"{str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
    return Cluster(ray, address)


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
            except ray.exceptions.RayError as e:
                missing = sum(k not in committed for k in shards[i])
                failures.append(f"shard {i}: {str(e).splitlines()[0]} ({missing} episodes not run)")
    if failures:
        raise RuntimeError("Ray actors failed; run the same command again to resume with the missing episodes: "
                           + "; ".join(failures))
