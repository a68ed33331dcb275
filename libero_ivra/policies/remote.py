"""A policy served over the network, on the runner's side: still a ``Policy``.

``OpenpiPolicy`` (a preset of kind ``remote``, e.g. ``openpi``) drives a foreign server the way openpi's
LIBERO client does; it records the server's metadata as the served model and never applies IVRA.

``RemotePolicy`` sends the project's own request form (``libero_ivra.serving.protocol``): per
replanning batch, one request holding every slot that needs a chunk, with the raw frames at the
protocol's render size, the raw robot state, the episode seed and env step and the run's IVRA
settings, so a served episode is bit-identical to the local one. It checks on connect that the
server serves what the run spec names (kind, model settings, observation, IVRA), and hands the
run the served model's identity to record. A lost server, an error reply or a malformed one is an
exception in ``act``: the episodes of that batch are stored as errors naming it; the next batch
connects again, and refuses a server that now serves another model.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from libero_ivra.errors import UserError
from libero_ivra.frames import Frames
from libero_ivra.kinds import REMOTE_KIND
from libero_ivra.policies.base import ChunkingPolicy
from libero_ivra.serving.client import Connection, ServerError
from libero_ivra.serving import openpi
from libero_ivra.serving.protocol import (LIBERO_STATE_KEYS, PROTOCOL, Item, Observation, ProtocolError, identity,
                                          read_chunk, read_chunks, request)

if TYPE_CHECKING:
    from libero_ivra.spec import RunSpec


def check_served(spec: RunSpec, url: str, metadata: Mapping[str, Any]) -> dict[str, Any]:
    """The served model's identity, once the server at ``url`` is known to serve what ``spec`` names."""
    if metadata.get("protocol") != PROTOCOL or "kind" not in metadata:
        raise UserError(f"the server at {url} is no libero-ivra policy server (its metadata names no kind); "
                        "a foreign server needs a preset of kind remote (e.g. --model openpi)")
    preset = spec.preset
    if metadata["kind"] != preset.kind:
        raise UserError(f"the server at {url} serves a {metadata['kind']} model ({metadata.get('model')}), "
                        f"this run's preset {preset.name!r} is {preset.kind}: pass --model {metadata.get('model')}")
    served = metadata.get("model_settings") or {}
    for name in sorted(set(served) | set(preset.model)):
        if served.get(name) != preset.model.get(name):
            raise UserError(f"the server at {url} runs {preset.kind} with {name} = {served.get(name)!r}, this run "
                            f"asks {preset.model.get(name)!r}: serve with the same preset settings")
    protocol = preset.protocol
    wanted = Observation(tuple(protocol.cameras), protocol.image_size, tuple(protocol.state))
    try:
        given = Observation.from_dict(metadata["observation"])
    except (KeyError, TypeError, ValueError):
        raise UserError(f"the server at {url} states no observation it reads") from None
    if given != wanted:
        raise UserError(f"the server at {url} reads {given.to_dict()}, this run's protocol renders "
                        f"{wanted.to_dict()}: serve with the same preset")
    if spec.ivra.enabled and not (metadata.get("ivra") or {}).get("applies"):
        raise UserError(f"the server at {url} cannot apply IVRA: run it without --ivra")
    return identity(metadata)


def served_identity(spec: RunSpec, url: str, metadata: Mapping[str, Any]) -> dict[str, Any]:
    """What a run against ``url`` records as the served model: a libero-ivra server's identity (once it is
    known to serve what ``spec`` names), or a foreign server's metadata as it came."""
    if spec.preset.kind == REMOTE_KIND:
        return {"foreign": True, "metadata": json.loads(json.dumps(metadata, sort_keys=True, default=str))}
    return check_served(spec, url, metadata)


class ServedPolicy(ChunkingPolicy):
    """What every policy answered by a server shares: the connection (made again after a loss, refused if the
    server then serves another model), and each slot's episode seed and env step."""

    def __init__(self, spec: RunSpec) -> None:
        super().__init__()
        self.spec, self.url = spec, spec.server
        protocol = spec.preset.protocol
        self.cameras, self.image_size, self.state_keys = tuple(protocol.cameras), protocol.image_size, tuple(protocol.state)
        self._seeds: dict[int, int] = {}
        self._steps: dict[int, int] = {}
        self._connection = Connection(self.url)
        self.identity = served_identity(spec, self.url, self._connection.metadata)

    def reset_slot(self, slot: int, seed: int) -> None:
        self._seeds[slot], self._steps[slot] = int(seed), 0

    def seek(self, slot: int, step: int) -> None:
        self._steps[slot] = int(step)

    def act(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        actions = super().act(slots, frames, instructions)
        for s in slots:
            self._steps[s] += 1
        return actions

    def _connected(self) -> Connection:
        if not self._connection.open:  # lost in an earlier batch: that batch's episodes are errors already
            try:
                self._connection = Connection(self.url)
            except UserError as e:
                raise ServerError(f"lost the server at {self.url}, and connecting again failed: {e}") from None
            if served_identity(self.spec, self.url, self._connection.metadata) != self.identity:
                self._connection.close()
                raise ServerError(f"the server at {self.url} now serves another model; this run keeps its own")
        return self._connection

    def close(self) -> None:
        self._connection.close()


class RemotePolicy(ServedPolicy):
    """One run's policy answered by a libero-ivra policy server at ``spec.server``, in the project's own form."""

    def __init__(self, spec: RunSpec) -> None:
        super().__init__(spec)
        self._ivra = spec.ivra.to_dict() if spec.ivra.enabled else {"enabled": False}

    def predict_chunks(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        items = [Item(s, self._seeds[s], self._steps[s], text, {k: f[k] for k in (*self.cameras, *self.state_keys)})
                 for s, f, text in zip(slots, frames, instructions)]
        return read_chunks(self._connected().infer(request(items, self._ivra)), len(items))


#: Model settings of a ``remote`` preset (``[model]``): the first actions of each chunk executed, the
#: size the client resizes both images to (openpi's examples/libero/main.py: replan_steps 5, 224).
OPENPI_SETTINGS = {"replan_steps": 5, "resize": 224}


class OpenpiPolicy(ServedPolicy):
    """A foreign server on openpi's LIBERO form, as openpi's ``examples/libero/main.py`` drives it: one
    request per slot (its client sends one observation), the first ``replan_steps`` actions of each chunk
    executed open loop."""

    def __init__(self, spec: RunSpec) -> None:
        unknown = sorted(set(spec.preset.model) - {*OPENPI_SETTINGS, "numerics"})
        if unknown:
            raise UserError(f"model preset {spec.preset.name!r}: unknown settings {', '.join(unknown)} "
                            f"(a remote preset takes {', '.join(OPENPI_SETTINGS)})")
        protocol = spec.preset.protocol
        if len(protocol.cameras) != 2 or tuple(protocol.state) != LIBERO_STATE_KEYS:
            raise UserError(f"model preset {spec.preset.name!r}: openpi's LIBERO form sends two cameras and the "
                            f"state {', '.join(LIBERO_STATE_KEYS)}")
        settings = {**OPENPI_SETTINGS, **spec.preset.model}
        self.replan_steps, self.resize = int(settings["replan_steps"]), int(settings["resize"])
        super().__init__(spec)

    def predict_chunks(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        chunks = []
        for f, text in zip(frames, instructions):
            chunk = read_chunk(self._connected().infer(openpi.observation(f, text, self.cameras, self.resize)))
            if len(chunk) < self.replan_steps:  # main.py asserts as much
                raise ProtocolError(f"the server's chunk holds {len(chunk)} actions, the preset executes "
                                    f"{self.replan_steps} (replan_steps)")
            chunks.append(chunk[: self.replan_steps])
        return np.stack(chunks)
