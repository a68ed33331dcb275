"""A policy served over the network, on the runner's side: still a ``Policy``.

``OpenpiPolicy`` (a preset of kind ``remote``, e.g. ``openpi``) drives a foreign server the way openpi's
LIBERO client does, ``DeployPolicy`` (``openvla_deploy``) OpenVLA's ``deploy.py`` over REST and json-numpy;
they record the server's metadata (if any) as the served model and never apply IVRA.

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
import urllib.request
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from libero_ivra.errors import UserError
from libero_ivra.frames import Frames
from libero_ivra.kinds import REMOTE_KIND
from libero_ivra.options import seconds_from_env
from libero_ivra.policies.base import ChunkingPolicy, Policy
from libero_ivra.serving import json_numpy, openpi
from libero_ivra.serving.client import REPLY_TIMEOUT_ENV, Connection, ServerError, check_reachable, check_url
from libero_ivra.serving.msgpack_numpy import CodecError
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
        return {"foreign": True, "form": spec.preset.model.get("form", "openpi"),
                "metadata": json.loads(json.dumps(metadata, sort_keys=True, default=str))}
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


#: Model settings of a ``remote`` preset (``[model]``): the first actions of each chunk executed (``chunk``,
#: openpi's examples/libero/main.py ``replan_steps``: 5), the size the client resizes both images to (224).
OPENPI_SETTINGS = {"chunk": 5, "resize": 224}


class OpenpiPolicy(ServedPolicy):
    """A foreign server on openpi's LIBERO form, as openpi's ``examples/libero/main.py`` drives it: one
    request per slot (its client sends one observation), the first ``chunk`` actions of each chunk
    executed open loop."""

    def __init__(self, spec: RunSpec) -> None:
        unknown = sorted(set(spec.preset.model) - {*OPENPI_SETTINGS, "numerics", "form"})
        if unknown:
            raise UserError(f"model preset {spec.preset.name!r}: unknown settings {', '.join(unknown)} "
                            f"(a remote preset takes {', '.join(OPENPI_SETTINGS)})")
        protocol = spec.preset.protocol
        if len(protocol.cameras) != 2 or tuple(protocol.state) != LIBERO_STATE_KEYS:
            raise UserError(f"model preset {spec.preset.name!r}: openpi's LIBERO form sends two cameras and the "
                            f"state {', '.join(LIBERO_STATE_KEYS)}")
        settings = {**OPENPI_SETTINGS, **spec.preset.model}
        self.chunk, self.resize = int(settings["chunk"]), int(settings["resize"])
        super().__init__(spec)

    def predict_chunks(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        chunks = []
        for f, text in zip(frames, instructions):
            chunk = read_chunk(self._connected().infer(openpi.observation(f, text, self.cameras, self.resize)))
            if len(chunk) < self.chunk:  # main.py asserts as much
                raise ProtocolError(f"the server's chunk holds {len(chunk)} actions, the preset executes {self.chunk}")
            chunks.append(chunk[: self.chunk])
        return np.stack(chunks)


#: Model settings of an OpenVLA ``deploy.py`` preset: the client's share of run_libero_eval.py's pipeline
#: (the server runs the processor and the model only) and the suffix of the statistics key it sends.
DEPLOY_SETTINGS = {"center_crop": True, "unnorm_key_suffix": ""}


class DeployPolicy(Policy):
    """OpenVLA's ``vla-scripts/deploy.py``: ``POST /act`` with ``{"image", "instruction", "unnorm_key"}`` in
    json-numpy, one 7-D action per step (reference/serving.md). deploy.py hands the image to the processor
    as it comes, so the client does what run_libero_eval.py does before: the JPEG round trip, the Lanczos
    resize to 224 and the centre crop (``prismatic.observation.libero_preprocess``), and after: the LIBERO
    gripper post-processing. One request per slot, one slot after another."""

    def __init__(self, spec: RunSpec) -> None:
        unknown = sorted(set(spec.preset.model) - {*DEPLOY_SETTINGS, "numerics", "form"})
        if unknown:
            raise UserError(f"model preset {spec.preset.name!r}: unknown settings {', '.join(unknown)} "
                            f"(an openvla-deploy preset takes {', '.join(DEPLOY_SETTINGS)})")
        settings = {**DEPLOY_SETTINGS, **spec.preset.model}
        self.url, self.cameras = spec.server.rstrip("/"), tuple(spec.preset.protocol.cameras[:1])
        self.image_size = spec.preset.protocol.image_size
        self.center_crop = bool(settings["center_crop"])
        self.unnorm_key = f"{spec.suite.checkpoint_suite}{settings['unnorm_key_suffix']}"
        self._reply_s = seconds_from_env(REPLY_TIMEOUT_ENV, 600.0, 0.1, 86400.0)
        self.identity = served_identity(spec, self.url, {})

    def reset(self, slot: int, seed: int) -> None:
        """Greedy decoding on the server keeps no per-episode state."""

    def act(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        from libero_ivra.policies.openvla.actions import postprocess_gripper
        from libero_ivra.policies.prismatic.observation import libero_preprocess

        actions = []
        for f, text in zip(frames, instructions):
            image = libero_preprocess(np.asarray(f[self.cameras[0]], dtype=np.uint8), crop=self.center_crop)
            actions.append(self._act(json_numpy.dumps({"image": image, "instruction": text,
                                                       "unnorm_key": self.unnorm_key})))
        return postprocess_gripper(np.stack(actions))

    def _act(self, body: str) -> np.ndarray:
        post = urllib.request.Request(f"{self.url}/act", data=body.encode(), method="POST",
                                      headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(post, timeout=self._reply_s) as answer:
                reply = json_numpy.loads(answer.read())
        except (OSError, CodecError) as e:  # URLError, HTTPError, timeouts and resets are OSErrors
            raise ServerError(f"no action from the server at {self.url} ({type(e).__name__}: {e})") from None
        if isinstance(reply, str):  # deploy.py answers "error" when its model call raised
            raise ServerError(f"server error: the server at {self.url} answered {reply!r}")
        action = np.asarray(reply)
        if action.dtype.kind != "f" or action.shape != (7,) or not np.isfinite(action).all():
            raise ProtocolError(f"the server's action is {action.dtype} of shape {action.shape}"
                                f"{'' if action.dtype.kind != 'f' or np.isfinite(action).all() else ' with non-finite values'}, "
                                "expected 7 finite floats")
        return action.astype(np.float64)


#: The client side of each foreign server a ``remote`` preset can name (its ``[model] form``).
REMOTE_FORMS = {"openpi": OpenpiPolicy, "openvla-deploy": DeployPolicy}


def foreign_policy(spec: RunSpec) -> Policy:
    """The policy that drives the foreign server a ``remote`` preset names."""
    form = spec.preset.model.get("form", "openpi")
    if form not in REMOTE_FORMS:
        raise UserError(f"model preset {spec.preset.name!r}: form must be one of {', '.join(REMOTE_FORMS)}, got {form!r}")
    return REMOTE_FORMS[form](spec)


def probe(spec: RunSpec) -> dict[str, Any]:
    """The served model's identity for a run against ``spec.server``: a UserError, within the connect deadline,
    when nothing answers there or what answers is not what ``spec`` names."""
    if spec.preset.kind == REMOTE_KIND and spec.preset.model.get("form") == "openvla-deploy":
        check_url(spec.server, ("http", "https"))
        check_reachable(spec.server)
        return served_identity(spec, spec.server, {})
    connection = Connection(spec.server)
    try:
        return served_identity(spec, spec.server, connection.metadata)
    finally:
        connection.close()
