"""A policy server on openpi's websocket protocol that wraps any ``Policy`` and batches clients.

As openpi's ``src/openpi/serving/websocket_policy_server.py`` (reference/serving.md, Server): the
metadata map on connect, one binary reply per binary request with ``server_timing {infer_ms,
prev_total_ms}``, an error as the traceback in a text frame followed by a close with code 1011
(INTERNAL_ERROR), ``GET /healthz`` answering 200 "OK". Additions: requests of all connections wait
in one queue and go to the policy together, up to ``batch_size`` items and at most
``max_wait_ms`` after the first; an API key (``Authorization: Api-Key <key>``), when set, is
checked before the websocket handshake, so a missing or wrong key never reaches the model.

Each request item names the client's slot and its episode's seed and step; the server keeps one
policy slot per (connection, client slot), reset when an episode starts (step 0), so per-slot
state (FLOWER's noise generator, a chunking policy's step) is the client's episode's own. In
``strict`` numerics a policy answers each item by its own forward, so a chunk is bit-identical
to the one served alone, whatever shares the batch.
"""

from __future__ import annotations

import asyncio
import hmac
import http
import ipaddress
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode
from websockets.http11 import Request, Response

from libero_ivra.errors import UserError
from libero_ivra.policies.base import Policy, answer_chunks
from libero_ivra.presets import IVRAConfig
from libero_ivra.serving.client import API_KEY_ENV
from libero_ivra.serving.msgpack_numpy import packb, unpackb
from libero_ivra.serving.protocol import Item, Observation, read_request, reply

LOOPBACK_NAMES = ("localhost",)
#: Policies (one per IVRA setting asked for) a server keeps loaded while no episode holds them.
KEPT_POLICIES = 2


def is_loopback(host: str) -> bool:
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_bind(host: str, api_key: str | None) -> None:
    """A server binds beyond loopback only with an API key (the caller passes ``host`` only when given)."""
    if not is_loopback(host) and not api_key:
        raise UserError(f"serving on {host} (beyond this machine) needs an API key: set {API_KEY_ENV} "
                        "(clients send the same), or serve on 127.0.0.1 and reach it through an SSH tunnel")


def _ivra_key(ivra: IVRAConfig) -> str:
    return repr(sorted(ivra.to_dict().items())) if ivra.enabled else "off"


@dataclass
class _Slot:
    index: int
    seed: int
    step: int


@dataclass
class Engine:
    """The policy side of a server: one policy per IVRA setting asked for, one slot per client slot.

    ``build(ivra)`` makes the policy for an IVRA setting (loading the model once per setting in use; at
    most ``KEPT_POLICIES`` stay loaded once no episode holds them);
    ``default`` is the setting a request gets when it names none. Runs in one thread.
    """

    build: Callable[[IVRAConfig], Policy]
    default: IVRAConfig
    applies_ivra: bool
    calls: int = 0  # policy calls made (one per batch and IVRA setting)
    items: int = 0  # chunks answered
    _policies: dict[str, Policy] = field(default_factory=dict)
    _slots: dict[tuple[str, Any], dict[tuple[int, Any], _Slot]] = field(default_factory=dict)
    _free: list[int] = field(default_factory=list)
    _next: int = 0

    def adopt(self, ivra: IVRAConfig, policy: Policy) -> None:
        """Serve ``policy`` (already built) for ``ivra``."""
        self._policies[_ivra_key(ivra)] = policy

    def policy(self, ivra: IVRAConfig) -> tuple[str, Policy]:
        if ivra.enabled and not self.applies_ivra:
            raise UserError("this server's policy does not apply IVRA: ask it for baselines only")
        key = _ivra_key(ivra)
        if key not in self._policies:
            self._release_idle()
            self._policies[key] = self.build(ivra)
        self._policies[key] = self._policies.pop(key)  # the most recently used last
        return key, self._policies[key]

    def _release_idle(self) -> None:
        """Keep at most ``KEPT_POLICIES`` loaded: close the least recently used that no episode holds
        (a sweep against one server asks for one IVRA setting after another)."""
        idle = [k for k in self._policies if not self._slots.get(k)]
        while len(self._policies) >= KEPT_POLICIES and idle:
            key = idle.pop(0)
            self._policies.pop(key).close()
            self._slots.pop(key, None)

    def settings(self, asked: Mapping[str, Any] | None) -> IVRAConfig:
        if asked is None:
            return self.default
        try:
            return IVRAConfig.from_dict(dict(asked)) if asked.get("enabled") else IVRAConfig()
        except (TypeError, ValueError) as e:
            raise UserError(f"IVRA settings of the request: {e}") from None

    def answer(self, requests: list[tuple[int, list[Item], Mapping[str, Any] | None]]) -> list[np.ndarray | BaseException]:
        """The chunks of each request ``(connection, items, ivra)``, or the exception that stopped them:
        a request's own fault (IVRA it cannot have, an episode it does not know) is its alone."""
        out: list[np.ndarray | BaseException | None] = [None] * len(requests)
        groups: dict[str, tuple[Policy, list[tuple[int, list[int]]]]] = {}
        for i, (connection, items, asked) in enumerate(requests):
            try:
                key, policy = self.policy(self.settings(asked))
                groups.setdefault(key, (policy, []))[1].append((i, self._assign(key, policy, connection, items)))
            except Exception as e:  # noqa: BLE001 - its client hears it
                out[i] = e
        for policy, members in groups.values():
            try:
                chunks = self._predict(policy, [(index, requests[i][1][j]) for i, indices in members
                                                for j, index in enumerate(indices)])
            except Exception as e:  # noqa: BLE001 - every request of the batch hears it
                for i, _ in members:
                    out[i] = e
                continue
            start = 0
            for i, indices in members:
                out[i], start = chunks[start:start + len(indices)], start + len(indices)
        return out  # type: ignore[return-value]

    def _assign(self, key: str, policy: Policy, connection: int, items: list[Item]) -> list[int]:
        """The policy slot of each item, reset where its episode starts and set to its step."""
        slots = self._slots.setdefault(key, {})
        indices = []
        for it in items:
            slot = slots.get((connection, it.slot))
            if it.step == 0 or slot is None or slot.seed != it.seed:
                if it.step != 0:
                    raise UserError(f"no episode state for client slot {it.slot} at step {it.step}: an episode "
                                    "starts at step 0 (did the server restart mid-episode?)")
                if slot is None:
                    slot = slots[(connection, it.slot)] = _Slot(self._take(), it.seed, 0)
                slot.seed = it.seed
                policy.reset(slot.index, it.seed)
            slot.step = it.step
            indices.append(slot.index)
        return indices

    def _predict(self, policy: Policy, work: list[tuple[int, Item]]) -> np.ndarray:
        """One policy call for every (slot, item) of a batch: ``[len(work), T, 7]`` float64."""
        self.calls += 1
        self.items += len(work)
        return answer_chunks(policy, [index for index, _ in work], [it.step for _, it in work],
                             [it.frames for _, it in work], [it.instruction for _, it in work])

    def _take(self) -> int:
        if self._free:
            return self._free.pop()
        self._next += 1
        return self._next - 1

    def forget(self, connection: int) -> None:
        """Free the slots of a connection that closed."""
        for slots in self._slots.values():
            for k in [k for k in slots if k[0] == connection]:
                self._free.append(slots.pop(k).index)

    def close(self) -> None:
        for policy in self._policies.values():
            policy.close()
        self._policies.clear()


@dataclass
class _Pending:
    connection: int
    items: list[Item]
    ivra: Mapping[str, Any] | None
    done: asyncio.Future


class PolicyServer:
    """Serves an ``Engine`` on ``host:port`` (``port`` 0: any free port, ``port`` says which once started)."""

    def __init__(self, engine: Engine, metadata: Mapping[str, Any], observation: Observation, *,
                 host: str = "127.0.0.1", port: int = 8000, api_key: str | None = None,
                 batch_size: int = 1, max_wait_ms: float = 0.0) -> None:
        check_bind(host, api_key)
        if batch_size < 1:
            raise UserError(f"--batch-size must be at least 1, got {batch_size}")
        if not 0 <= max_wait_ms <= 10_000:
            raise UserError(f"--max-wait-ms must lie in 0..10000, got {max_wait_ms:g}")
        self.engine, self.observation = engine, observation
        self.metadata = {**metadata, "batch_size": batch_size, "max_wait_ms": max_wait_ms}
        self.host, self.port, self.api_key = host, port, api_key
        self.batch_size, self.max_wait_s = batch_size, max_wait_ms / 1000.0
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        self._queue: asyncio.Queue[_Pending] | None = None
        self._server: Server | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._connections = 0

    # HTTP before the handshake: health check and API key.

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.api_key:
            given = request.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Api-Key {self.api_key}".encode()):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong API key\n")
        return None

    # One connection.

    async def _handle(self, ws: ServerConnection) -> None:
        self._connections += 1
        connection = self._connections
        loop = asyncio.get_running_loop()
        await ws.send(packb(self.metadata))
        prev_total_ms: float | None = None
        try:
            async for frame in ws:
                started = time.monotonic()
                try:
                    if isinstance(frame, str):
                        raise UserError("requests are binary msgpack-numpy frames, not text")
                    items, ivra, single = read_request(unpackb(frame), self.observation)
                    pending = _Pending(connection, items, ivra, loop.create_future())
                    infer_started = time.monotonic()
                    await self._queue.put(pending)
                    chunks = await pending.done
                    timing = {"infer_ms": (time.monotonic() - infer_started) * 1000.0}
                    if prev_total_ms is not None:
                        timing["prev_total_ms"] = prev_total_ms
                    await ws.send(packb(reply(chunks, single, timing)))
                    prev_total_ms = (time.monotonic() - started) * 1000.0
                except ConnectionClosed:
                    raise
                except Exception:  # noqa: BLE001 - openpi: the traceback as text, then close with 1011
                    await ws.send(traceback.format_exc())
                    await ws.close(CloseCode.INTERNAL_ERROR, "internal server error")
                    break
        except ConnectionClosed:
            pass
        finally:
            await loop.run_in_executor(self._executor, self.engine.forget, connection)

    # The batcher: gathers requests, makes one policy call in the policy thread.

    async def _batches(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = [await self._queue.get()]
            n = len(batch[0].items)
            deadline = loop.time() + self.max_wait_s
            while n < self.batch_size:
                if self._queue.empty():
                    left = deadline - loop.time()
                    if left <= 0:
                        break
                    try:
                        batch.append(await asyncio.wait_for(self._queue.get(), left))
                    except TimeoutError:
                        break
                else:
                    batch.append(self._queue.get_nowait())
                n += len(batch[-1].items)
            results = await loop.run_in_executor(
                self._executor, self.engine.answer, [(p.connection, p.items, p.ivra) for p in batch])
            for p, result in zip(batch, results):
                if p.done.done():
                    continue
                if isinstance(result, BaseException):
                    p.done.set_exception(result)
                else:
                    p.done.set_result(result)

    async def run(self, ready: Callable[[int], None] | None = None, stop: asyncio.Future | None = None) -> None:
        """Serve until ``stop`` resolves (or for ever); ``ready(port)`` once listening."""
        self._queue = asyncio.Queue()
        batcher = asyncio.create_task(self._batches())
        try:
            async with serve(self._handle, self.host, self.port, process_request=self._process_request,
                             compression=None, max_size=None) as server:
                self._server = server
                self.port = next(iter(server.sockets)).getsockname()[1]
                if ready:
                    ready(self.port)
                await (stop if stop is not None else asyncio.get_running_loop().create_future())
        except OSError as e:
            raise UserError(f"cannot serve on {self.host}:{self.port}: {e.strerror or e}") from None
        finally:
            batcher.cancel()

    # In a thread (tests, benchmarks, crosscheck).

    def start(self, wait_s: float = 30.0) -> int:
        """Serve from a background thread; returns the port once listening."""
        started = threading.Event()
        failure: list[BaseException] = []

        def main() -> None:
            self._loop = asyncio.new_event_loop()
            self._stop = self._loop.create_future()
            try:
                self._loop.run_until_complete(self.run(lambda _port: started.set(), self._stop))
            except BaseException as e:  # noqa: BLE001 - reported to start()
                failure.append(e)
                started.set()
            finally:
                self._loop.close()

        self._thread = threading.Thread(target=main, name="policy-server", daemon=True)
        self._thread.start()
        if not started.wait(wait_s) or failure:
            raise failure[0] if failure else RuntimeError("the policy server did not start")
        return self.port

    def stop(self) -> None:
        if self._thread is None:
            return
        self._loop.call_soon_threadsafe(lambda: self._stop.done() or self._stop.set_result(None))
        self._thread.join(10)
        self._thread = None
        self._executor.shutdown(wait=True)
