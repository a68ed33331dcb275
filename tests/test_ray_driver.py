"""The Ray driver's loss rules on scripted actors (no Ray process): keys of a lost actor go back to the
head of the queue and run elsewhere, a key lost three times is stored as an error naming the node and
the exit cause, and a run whose every actor is lost stops with one line counting what did not run.

The real clusters of ``tests/test_ray.py`` show the same rules end to end (a killed actor, a removed
node); these tests reach the limits that would take minutes of real losses there.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from libero_ivra.errors import UserError
from libero_ivra.run import ray_backend
from libero_ivra.spec import EpisodeKey
from libero_ivra.store import EpisodeRecord, Node

DEATH = ("The actor died unexpectedly before finishing this task.\n\tclass_name: PullActor\n\tactor_id: ab12\n"
         "\tpid: 4242\n\tnamespace: ns\n\tip: 10.0.0.7\nThe actor died because its node has died. Node Id: {node}\n"
         "\tthe actor's node was terminated: spot instance preempted")


class _Error(Exception):
    pass


class _ActorDied(_Error):
    def __init__(self, node: str) -> None:
        super().__init__()
        self.error_msg = DEATH.format(node=node)


class _TaskError(_Error):
    def __init__(self, cause: Exception) -> None:
        super().__init__()
        self.cause = cause


class FakeRay:
    """What the driver uses of Ray: ``wait`` answers the oldest ready call first, ``get`` runs it."""

    class exceptions:
        RayError = _Error
        RayTaskError = _TaskError

    def __init__(self) -> None:
        self.killed: list[FakeActor] = []

    def wait(self, refs, num_returns, timeout):
        ready = [r for r in refs if r.ready()][:num_returns]
        return ready, [r for r in refs if r not in ready]

    def get(self, ref):
        return ref.value()

    def kill(self, handle) -> None:
        self.killed.append(handle)


class _Ref:
    def __init__(self, value, ready=lambda: True) -> None:
        self.value, self.ready = value, ready


class _Method:
    def __init__(self, fn, ready=lambda: True) -> None:
        self._fn, self._ready = fn, ready

    def remote(self, *args):
        """Served at once, as a real actor would serve it; what it returns or raises is read by ``get``."""
        try:
            result = self._fn(*args)
        except _Error as e:
            error = e

            def value():
                raise error
        else:
            def value():
                return result
        return _Ref(value, self._ready)


class FakeActor:
    """An actor with ``slots`` slots that finishes every key it is given by its next answer; ``dies_holding``:
    it dies (its node lost) on the first answer after it was given keys. ``starts``: whether it ever starts."""

    def __init__(self, name: str, slots: int = 1, dies_holding: bool = False, starts: bool = True) -> None:
        self.node_info = Node(f"{name}-node-id", "10.0.0.7", f"host-{name}")
        self.slots, self.dies_holding, self.closed = slots, dies_holding, False
        self.held: list[EpisodeKey] = []
        self.ran: list[EpisodeKey] = []
        self.node = _Method(lambda: self.node_info, ready=lambda: starts)
        self.run = _Method(lambda: {}, ready=lambda: self.closed)
        self.exchange = _Method(self._exchange)
        self.wake = _Method(lambda: None)
        self.close = _Method(self._close)

    def _exchange(self, keys, more):
        self.held += keys
        if self.held and self.dies_holding:
            raise _ActorDied(self.node_info.node_id)
        done, self.held = self.held, []
        self.ran += done
        return [(_record(k), None) for k in done], self.slots

    def _close(self):
        self.closed = True


def _record(key: EpisodeKey) -> EpisodeRecord:
    return EpisodeRecord(key, False, 3, 0.1, None, key.seed(), np.zeros((3, 7)))


KEYS = [EpisodeKey("libero_goal", 0, t) for t in range(4)]


def _drive(actors: list[FakeActor], n: int, keys=KEYS):
    ray, made, committed = FakeRay(), iter(actors), []
    driver = ray_backend._Driver(ray, lambda: next(made), list(keys), 7, committed.append, Path("/nonexistent"))
    driver.drive(n)
    return committed, ray


def test_a_lost_actors_keys_run_on_the_others_and_each_episode_is_committed_once_with_its_node():
    lost, first, replacement = FakeActor("a", dies_holding=True), FakeActor("b"), FakeActor("c")
    committed, ray = _drive([lost, first, replacement], n=2)
    assert sorted(r.key for r in committed) == KEYS  # nothing missing, nothing twice
    assert not any(r.error for r in committed)
    assert {r.key: r.node.node_id for r in committed} == {**{k: "b-node-id" for k in first.ran},
                                                         **{k: "c-node-id" for k in replacement.ran}}
    assert KEYS[0] in first.ran + replacement.ran  # the lost actor's key ran elsewhere
    assert first.closed and set(ray.killed) == {first, replacement}  # closed at the end, then let go


def test_a_key_lost_three_times_is_stored_as_an_error_naming_the_node_and_the_exit_cause():
    actors = [FakeActor(name, dies_holding=True) for name in "abc"] + [FakeActor("d")]
    committed, _ = _drive(actors, n=1, keys=KEYS[:2])
    by_key = {r.key: r for r in committed}
    assert sorted(by_key) == KEYS[:2] and len(committed) == 2
    error = by_key[KEYS[0]].error  # the head of the queue each time: lost on a, b and c, then given up
    assert error == ("Ray actor on node c-node-id (10.0.0.7, host-c) lost: The actor died because its node has died. "
                     "Node Id: c-node-id; the actor's node was terminated: spot instance preempted "
                     "(gave up after 3 attempts)")
    assert by_key[KEYS[0]].node.node_id == "c-node-id" and by_key[KEYS[0]].steps == 0
    assert by_key[KEYS[1]].error is None and actors[3].ran == [KEYS[1]]


def test_a_run_whose_every_actor_is_lost_stops_with_one_line_counting_what_did_not_run(monkeypatch):
    monkeypatch.setattr(ray_backend, "REPLACEMENT_WAIT_S", 0.0)
    actors = [FakeActor("a", dies_holding=True), FakeActor("b", dies_holding=True),
              FakeActor("c", starts=False), FakeActor("d", starts=False)]  # the replacements never get room
    with pytest.raises(UserError) as exc:
        _drive(actors, n=2)
    line = str(exc.value)
    assert line.startswith("every Ray actor was lost and none could be started again within 0 s (Ray actor on node ")
    assert line.endswith(", 4 episodes not run") and "\n" not in line
