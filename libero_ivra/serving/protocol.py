"""What travels between a client and a policy server, on openpi's websocket protocol.

openpi ``src/openpi/serving/websocket_policy_server.py`` and ``websocket_client_policy.py``
(reference/serving.md): on connect the server sends one metadata map; then each binary request
gets one binary reply ``{"actions": ..., "server_timing": {"infer_ms", "prev_total_ms"}}``; a
server error is a text frame (then a close).

A request comes in one of two forms:

- **openpi's LIBERO keys**, as ``examples/libero/main.py`` sends them: ``observation/image`` and
  ``observation/wrist_image`` (HxWx3 uint8), ``observation/state`` (8-D: eef pos, axis-angle,
  gripper qpos) and ``prompt``; the reply's ``actions`` is one chunk ``(T, 7)``. The form carries
  no episode, so each request is answered as the first chunk of an episode of seed 0.
- **the project's own form** (``FORM`` under the key ``libero_ivra``): a batch of items, each
  with the client's slot, the episode seed and env step (for key-derived noise), the
  instruction, and the raw frames at the protocol's render size with the raw robot state;
  optionally the IVRA settings for the whole request. The reply's ``actions`` is ``(B, T, 7)``
  float64, so a remote episode is bit-identical to the local one.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

#: The wire protocol every libero-ivra server speaks, as its metadata names it.
PROTOCOL = "openpi-websocket/msgpack-numpy"
#: The key and version of the project's own request form.
FORM_KEY = "libero_ivra"
FORM = 1
OPENPI_IMAGE, OPENPI_WRIST, OPENPI_STATE, OPENPI_PROMPT = (
    "observation/image", "observation/wrist_image", "observation/state", "prompt")
#: The robot state openpi's 8-D LIBERO state is made of (examples/libero/main.py: eef pos,
#: quat2axisangle(eef quat), gripper qpos), by robosuite name.
LIBERO_STATE_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
ACTION_DIM = 7


class ProtocolError(ValueError):
    """A request or reply that does not follow the protocol; the message names the fault."""


@dataclass(frozen=True)
class Observation:
    """What a served policy reads: its cameras at their render size, and its robot state."""

    cameras: tuple[str, ...]
    image_size: int
    state_keys: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"cameras": list(self.cameras), "image_size": self.image_size, "state": list(self.state_keys)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Observation":
        return cls(tuple(d["cameras"]), int(d["image_size"]), tuple(d["state"]))


@dataclass(frozen=True)
class Item:
    """One slot's request for a chunk: the episode seed and env step, the instruction, the frames."""

    slot: int
    seed: int
    step: int
    instruction: str
    frames: Mapping[str, np.ndarray]


# Requests.

def request(items: Sequence[Item], ivra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The project's own request form for a batch of items (``ivra``: settings for this request)."""
    message: dict[str, Any] = {FORM_KEY: FORM, "items": [
        {"slot": it.slot, "seed": it.seed, "step": it.step, "prompt": it.instruction,
         "frames": {k: np.ascontiguousarray(v) for k, v in it.frames.items()}} for it in items]}
    if ivra is not None:
        message["ivra"] = dict(ivra)
    return message


def read_request(message: Any, observation: Observation) -> tuple[list[Item], dict | None, bool]:
    """The items of a request in either form, the IVRA settings it asks for (None: the server's), and
    whether it came in openpi's single-observation form (its reply is one chunk)."""
    if not isinstance(message, dict):
        raise ProtocolError(f"a request must be a map, got {type(message).__name__}")
    if FORM_KEY not in message:
        return [_openpi_item(message, observation)], None, True
    if message[FORM_KEY] != FORM:
        raise ProtocolError(f"request form {message[FORM_KEY]!r} is not this server's ({FORM})")
    items = message.get("items")
    if not isinstance(items, list) or not items:
        raise ProtocolError("a request's 'items' must be a non-empty list")
    ivra = message.get("ivra")
    if ivra is not None and not isinstance(ivra, dict):
        raise ProtocolError("a request's 'ivra' must be a map of IVRA settings")
    return [_item(it, observation) for it in items], ivra, False


def _item(raw: Any, observation: Observation) -> Item:
    if not isinstance(raw, dict):
        raise ProtocolError("each request item must be a map")
    for name in ("slot", "seed", "step"):
        if not isinstance(raw.get(name), int) or raw[name] < 0:
            raise ProtocolError(f"request item field {name!r} must be a non-negative integer")
    if not isinstance(raw.get("prompt"), str):
        raise ProtocolError("request item field 'prompt' must be a string")
    frames = raw.get("frames")
    if not isinstance(frames, dict):
        raise ProtocolError("request item field 'frames' must be a map")
    for cam in observation.cameras:
        _check_image(frames.get(cam), cam, observation.image_size)
    for key in observation.state_keys:
        value = frames.get(key)
        if not (isinstance(value, np.ndarray) and value.dtype.kind == "f" and value.ndim == 1):
            raise ProtocolError(f"state {key!r} must be a 1-D float array")
    return Item(raw["slot"], raw["seed"], raw["step"], raw["prompt"], frames)


def _check_image(value: Any, name: str, size: int | None) -> None:
    if not (isinstance(value, np.ndarray) and value.dtype == np.uint8 and value.ndim == 3 and value.shape[2] == 3):
        raise ProtocolError(f"image {name!r} must be an HxWx3 uint8 array")
    if size is not None and value.shape[:2] != (size, size):
        raise ProtocolError(f"image {name!r} is {value.shape[0]}x{value.shape[1]}, the policy reads {size}x{size}")


def axis_angle_to_quat(axis_angle: np.ndarray) -> np.ndarray:
    """robosuite's (x, y, z, w) quaternion of an axis-angle vector (the inverse of openpi's quat2axisangle)."""
    angle = float(np.linalg.norm(axis_angle))
    if angle < 1e-10:
        return np.array([0.0, 0.0, 0.0, 1.0])
    axis = np.asarray(axis_angle, dtype=np.float64) / angle
    return np.concatenate([axis * math.sin(angle / 2), [math.cos(angle / 2)]])


def _openpi_item(message: dict, observation: Observation) -> Item:
    """openpi's LIBERO observation as a policy's frames: the images as the policy's first two cameras
    (at the size the client resized them to), the 8-D state back into the robot state it was made of."""
    prompt = message.get(OPENPI_PROMPT)
    if not isinstance(prompt, str):
        raise ProtocolError(f"an openpi request needs {OPENPI_PROMPT!r} (a string) besides "
                            f"{OPENPI_IMAGE!r}, {OPENPI_WRIST!r} and {OPENPI_STATE!r}")
    frames: dict[str, np.ndarray] = {}
    for cam, key in zip(observation.cameras, (OPENPI_IMAGE, OPENPI_WRIST)):
        _check_image(message.get(key), key, None)
        frames[cam] = message[key]
    if len(observation.cameras) > 2:
        raise ProtocolError("openpi's LIBERO form carries two images; this policy reads "
                            f"{len(observation.cameras)} cameras: use the libero_ivra form")
    if observation.state_keys:
        if observation.state_keys != LIBERO_STATE_KEYS:
            raise ProtocolError(f"this policy reads the state {list(observation.state_keys)}, which openpi's "
                                "8-D LIBERO state does not hold: use the libero_ivra form")
        state = message.get(OPENPI_STATE)
        if not (isinstance(state, np.ndarray) and state.shape == (8,) and state.dtype.kind == "f"):
            raise ProtocolError(f"{OPENPI_STATE!r} must be an 8-D float array (eef pos, axis-angle, gripper qpos)")
        state = state.astype(np.float64)
        frames.update({"robot0_eef_pos": state[:3], "robot0_eef_quat": axis_angle_to_quat(state[3:6]),
                       "robot0_gripper_qpos": state[6:]})
    return Item(0, 0, 0, prompt, frames)


# Replies.

def reply(chunks: np.ndarray, single: bool, timing: Mapping[str, float]) -> dict[str, Any]:
    """A reply: one chunk ``(T, 7)`` for openpi's form, the batch ``(B, T, 7)`` for ours, with timing."""
    return {"actions": chunks[0] if single else chunks, "server_timing": dict(timing)}


def read_chunks(message: Any, n: int) -> np.ndarray:
    """The ``(n, T, 7)`` float64 chunks of a reply to ``n`` items; a ProtocolError naming the fault."""
    return _actions(message, (n, None, ACTION_DIM))


def read_chunk(message: Any) -> np.ndarray:
    """The ``(T, 7)`` float64 chunk of a reply in openpi's form."""
    return _actions(message, (None, ACTION_DIM))


def _actions(message: Any, shape: tuple[int | None, ...]) -> np.ndarray:
    if not isinstance(message, dict) or "actions" not in message:
        raise ProtocolError("the server's reply has no 'actions'")
    actions = message["actions"]
    if not isinstance(actions, np.ndarray):
        raise ProtocolError(f"the server's 'actions' is a {type(actions).__name__}, not an array")
    if actions.dtype.kind != "f":
        raise ProtocolError(f"the server's 'actions' have dtype {actions.dtype}, expected float")
    want = tuple("T" if s is None else s for s in shape)
    if actions.ndim != len(shape) or any(s is not None and a != s for a, s in zip(actions.shape, shape)) \
            or 0 in actions.shape:
        raise ProtocolError(f"the server's 'actions' have shape {actions.shape}, expected {want}")
    if not np.isfinite(actions).all():
        bad = np.argwhere(~np.isfinite(actions))[0]
        raise ProtocolError(f"the server's 'actions' hold {actions[tuple(bad)]} at index {tuple(int(i) for i in bad)}")
    return actions.astype(np.float64)


# Metadata.

#: The metadata fields that say which model answers: a run records them, and never mixes two.
IDENTITY_FIELDS = ("kind", "model", "model_settings", "checkpoint", "ivra")


def identity(metadata: Mapping[str, Any]) -> dict[str, Any]:
    """The served model's identity in a server's metadata (what a run records and compares); of the
    checkpoint, its content digest only (where the server keeps it is the server's business)."""
    found = {k: metadata.get(k) for k in IDENTITY_FIELDS}
    if isinstance(found["checkpoint"], dict):
        found["checkpoint"] = {"digest": found["checkpoint"].get("digest")}
    return found
