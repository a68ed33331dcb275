"""What "the same reset" means, and the reference a reset is checked against.

Shared by ``tests/test_resets.py`` (representative scenes) and ``benchmarks/check_resets.py``
(every task of every suite).

The reference is LIBERO's hard reset as the reference loop runs it: a freshly built task env,
its RNG put at the protocol's stream start once, then ``reset(); set_init_state(init[k])`` for k = 0, 1, ..., each followed by an episode of
fixed random actions. Compared bit for bit, after the reset and after the episode's steps:

- MjData's integration state (``mj_getState(mjSTATE_INTEGRATION)``: time, qpos, qvel, act,
  qacc_warmstart, ctrl, applied forces, mocap poses, equality flags, user and plugin data) and
  what an episode reads from MjData: body, geom, site and camera poses, sensordata, qacc,
  actuator, bias and constraint forces, the contacts and their forces;
- every array of MjModel;
- NumPy's global RNG state;
- what LIBERO's site-relative placement reads during the reset (site and body poses, before the
  new fixture poses are written);
- the frames of the protocol's cameras (after the reset, and after the last step), and ``done``
  after every step.

MjData's other arena arrays (islands, the sparse constraint Jacobian) are not compared: MuJoCo
allocates them but does not write them under these models' options (islands off, dense
Jacobian), so they hold whatever the allocator left, in a fresh MjData too.
"""

from __future__ import annotations

import contextlib
import hashlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from unittest import mock

import numpy as np

from libero_ivra.presets import Protocol
from libero_ivra.sim.layouts import place_rng
from libero_ivra.sim.libero_env import LiberoTaskEnv
from libero_ivra.sim.resets import WRITTEN_MODEL_FIELDS
from libero_ivra.sim.simulator import simulator_models

STEPS = 50
DERIVED = ("xpos", "xquat", "xipos", "ximat", "geom_xpos", "geom_xmat", "site_xpos", "site_xmat", "cam_xpos",
           "cam_xmat", "light_xpos", "subtree_com", "sensordata", "qacc", "qfrc_actuator", "qfrc_bias",
           "qfrc_constraint", "actuator_force", "cacc", "cfrc_int", "cfrc_ext", "qM")


def actions(trial: int) -> np.ndarray:
    """The episode's fixed random actions: arm deltas in [-1, 1], the gripper closing and opening."""
    rng = np.random.default_rng(1000 + trial)
    out = rng.uniform(-1.0, 1.0, size=(STEPS, 7))
    out[:, 6] = np.where(out[:, 6] > 0, 1.0, -1.0)
    return out


@dataclass
class Snapshot:
    digests: dict[str, bytes]  # array name -> digest of its dtype, shape and bytes (a model is ~200 MB)

    def differences(self, other: "Snapshot") -> list[str]:
        """The names of the arrays that are not bit-identical."""
        names = self.digests.keys() | other.digests.keys()
        return sorted(n for n in names if self.digests.get(n) != other.digests.get(n))


def _digest(array: np.ndarray) -> bytes:
    array = np.ascontiguousarray(array)
    h = hashlib.sha1(f"{array.dtype.str}{array.shape}".encode())
    h.update(array.reshape(-1).view(np.uint8))
    return h.digest()


def snapshot(env: LiberoTaskEnv, frames: dict[str, np.ndarray] | None, dones: list[bool] | None = None) -> Snapshot:
    import mujoco

    sim = env._env.env.sim
    m, d = sim.model._model, sim.data._data
    arrays: dict[str, np.ndarray] = {}
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, state, spec)
    arrays["data.integration_state"] = state
    for name in DERIVED:
        arrays[f"data.{name}"] = getattr(d, name)
    arrays["data.contact.geom"] = d.contact.geom[:d.ncon]
    arrays["data.contact.pos"] = d.contact.pos[:d.ncon]
    arrays["data.efc_force"] = d.efc_force[:d.nefc]
    for name in dir(m):
        value = getattr(m, name) if not name.startswith("_") else None
        if isinstance(value, np.ndarray):
            arrays[f"model.{name}"] = value
    _, keys, pos, has_gauss, gauss = np.random.get_state()
    arrays["rng"] = np.concatenate([keys.astype(np.float64), [pos, has_gauss, gauss]])
    for cam, img in (frames or {}).items():
        arrays[f"frame.{cam}"] = np.asarray(img)
    if dones is not None:
        arrays["done"] = np.array(dones)
    return Snapshot({name: _digest(a) for name, a in arrays.items()})


def episode(env: LiberoTaskEnv, trial: int, start: Callable[[], dict[str, np.ndarray]], steps: int = STEPS
            ) -> tuple[Snapshot, Snapshot]:
    """Snapshots after ``start()`` (the reset, returning its frames) and after the trial's first ``steps`` fixed actions."""
    with placement_probe() as placement:
        reset_frames = start()
    after_reset = snapshot(env, reset_frames)
    after_reset.digests.update(placement)
    dones, frames = [], None
    for i, action in enumerate(actions(trial)[:steps]):
        frames, done = env.step(action, render=i == steps - 1)
        dones.append(done)
    return after_reset, snapshot(env, frames, dones)


@contextlib.contextmanager
def placement_probe() -> Iterator[dict[str, bytes]]:
    """Digests of the sim LIBERO's site-relative placement reads (sites and bodies), at its last call.

    It runs inside the reset, after the fixtures' compiled poses and the kinematics are set and
    before the new fixture poses are written: a hard reset shows it the freshly compiled scene.
    """
    from libero.libero.envs.regions.base_region_sampler import SiteSequentialCompositeSampler

    seen: dict[str, bytes] = {}
    original = SiteSequentialCompositeSampler.sample

    def sample(self, sim, *args, **kwargs):
        for name in ("site_xpos", "site_xmat", "xpos", "xquat"):
            seen[f"placement.{name}"] = _digest(getattr(sim.data._data, name))
        return original(self, sim, *args, **kwargs)

    with mock.patch.object(SiteSequentialCompositeSampler, "sample", sample):
        yield seen


def reference(benchmark: str, task_id: int, protocol: Protocol, trials: int) -> dict[int, tuple[Snapshot, Snapshot]]:
    """Trials ``0..trials-1`` as the reference loop runs them: one fresh env, LIBERO's hard reset per trial."""
    assert protocol.layouts == "reference", "a reference loop gives each trial its own layout"
    env = LiberoTaskEnv(benchmark, task_id, protocol, hard_reset=True)
    try:
        place_rng(env._resets, protocol, benchmark, task_id, 0)  # the stream's start
        def start(k: int) -> dict[str, np.ndarray]:
            with simulator_models(protocol.simulator):
                env._env.reset()
            env._cameras.install()
            return env.frames(env._cameras.run(lambda: env._env.set_init_state(env.init_states[k]), True))

        return {k: episode(env, k, lambda k=k: start(k)) for k in range(trials)}
    finally:
        env.close()


Run = tuple[int, "str | None"]  # (trial, restored piece left out of its reset, or None)


def ours(benchmark: str, task_id: int, protocol: Protocol, runs: list[Run], hard_reset: bool = False
         ) -> list[tuple[Snapshot, Snapshot]]:
    """The given trials, in this order, in one env of ours, each after the previous one's episode.

    A trial with a piece left out starts after complete resets (or after a trial that left out
    another piece, which its reset restores), so what differs comes from that piece alone; its RNG
    states before and after it were reached exactly before, and a known state is never overwritten,
    so it misleads no later trial.
    """
    env = LiberoTaskEnv(benchmark, task_id, protocol, hard_reset=hard_reset)
    try:
        out = []
        for trial, left_out in runs:
            with leaving_out(left_out) if left_out else contextlib.nullcontext():
                out.append(episode(env, trial, lambda trial=trial: env.start(trial)))
        return out
    finally:
        env.close()


def mismatches(expected: dict[int, tuple[Snapshot, Snapshot]], runs: list[Run], got: list[tuple[Snapshot, Snapshot]]
               ) -> dict[str, list[str]]:
    """``{"trial 1 after reset": [array names], ...}`` for every comparison that is not bit-identical."""
    out = {}
    for (k, left_out), (reset_got, steps_got) in zip(runs, got, strict=True):
        reset_expected, steps_expected = expected[k]
        label = f"trial {k}" + (f" without {left_out}" if left_out else "")
        for when, a, b in (("after reset", reset_expected, reset_got), (f"after {STEPS} steps", steps_expected, steps_got)):
            if diff := a.differences(b):
                out[f"{label} {when}"] = diff
    return out


#: What the fast reset restores, each of which can be left out to show that it is needed: the
#: compiled model's written fields (the fixtures' poses, the site colours), the growing
#: property-sampler list, the gripper action, a new sim's forward passes.
MODEL_PIECES = {"body_poses": ("body_pos", "body_quat"), "site_rgba": ("site_rgba",)}
METHOD_PIECES = {"property_samplers": "_restore_property_samplers", "gripper_action": "_zero_gripper_actions",
                 "forward_passes": "_forward_as_built"}
PIECES = (*MODEL_PIECES, *METHOD_PIECES)
assert sorted(f for fields in MODEL_PIECES.values() for f in fields) == sorted(WRITTEN_MODEL_FIELDS)


@contextlib.contextmanager
def leaving_out(piece: str) -> Iterator[None]:
    """While active, the fast reset restores everything but ``piece`` (model fields keep the last episode's values)."""
    from libero_ivra.sim.resets import SceneResets

    if piece in MODEL_PIECES:
        restore = SceneResets._restore_scene

        def without(self):
            model = self._inner.sim.model
            kept = {name: getattr(model, name).copy() for name in MODEL_PIECES[piece]}
            restore(self)
            for name, value in kept.items():
                getattr(model, name)[:] = value

        patch = mock.patch.object(SceneResets, "_restore_scene", without)
    elif piece in METHOD_PIECES:
        patch = mock.patch.object(SceneResets, METHOD_PIECES[piece], lambda self: None)
    else:
        raise ValueError(f"unknown piece {piece!r}; one of {', '.join(PIECES)}")
    with patch:
        yield
