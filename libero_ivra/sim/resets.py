"""How a task env resets between trials: as LIBERO's hard reset does, without rebuilding the scene.

LIBERO resets hard (robosuite 1.4.0 ``MujocoEnv.reset`` with ``hard_reset=True``): it rebuilds
the scene's MJCF (``_load_model``: new robot, gripper, object and sampler instances), compiles a
new ``MjModel``/``MjData`` (``_initialize_sim``), creates a new render context, runs
``_reset_internal`` (robot and controller reset, fixture and object placement drawn from NumPy's
global RNG) and gives the observables new sensors: 2-5 s per trial. Every hard reset of a task env
compiles the same XML, so the fast reset keeps the compiled model and restores, before the steps
of robosuite's reset that follow the rebuild (``sim.reset()``, the forward passes of a new sim and
render context, ``_reset_internal``, observables reset, first observations), what they would
otherwise leave from the previous episode:

- the compiled model's written fields (``WRITTEN_MODEL_FIELDS``, recorded as the env's scene was
  compiled, before its first placement wrote them): the placement writes the sampled fixture poses
  into ``model.body_pos``/``body_quat``, and the samplers of objects placed on fixture sites read
  those sites before the new fixture poses are written; site colours;
- the number of scene loads: every ``_load_model`` appends one more set of open/close and
  turn-on/off samplers to ``object_property_initializers`` (LIBERO never clears the list), each
  of which draws once per reset, so the k-th reset of a freshly built env draws ``k + 1`` sets,
  one per load so far, retries after a ``RandomizationError`` included (LIBERO's
  ``ControlEnv.reset`` loop reloads the scene each time);
- the gripper's ``current_action``: a rebuilt gripper starts at zero, robosuite 1.4.0 never zeroes
  it on a soft reset, and the gripper command integrates it;
- the forward passes of a new sim: MuJoCo's forward writes ``qacc_warmstart``, where the
  constraint solver starts next, and a hard reset makes two before its placement (the new sim's,
  the new render context's); without them a scene whose solver stops short of convergence
  (libero_object_object task 4) ends its forward passes a few bits apart.

Renewed by these steps themselves: ``MjData`` (``mj_resetData``; then ``_reset_internal`` and
the forward passes compute everything the episode reads), the robot's joint positions, controller
(``Robot.reset`` loads a new one) and buffers, the observables and their sampling clocks
(``Observable.reset``), ``timestep``/``done``. Unchanged by construction: the render context reads
the model and data in place at every render, the observables keep their (gated) camera sensors
(``CameraGate``), and the env's other objects are rebuilt by a hard reset with identical content.
``benchmarks/check_resets.py`` compares the result with the hard reset, bit for bit, over tasks of
every suite, LIBERO-PRO variants included (docs/scale.md says which were checked);
``tests/test_resets.py`` checks two scenes that together carry every restored piece, and that
leaving out any one breaks the equality. ``--hard-reset`` keeps LIBERO's own reset.

Both resets take their draws from NumPy's global RNG, which ``layouts.place_rng`` positions with
``seek``: the state before each reset of the reference stream is kept once reached, so the trials
of a task run in order cost one reset each rather than replaying every earlier one.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Hashable, Iterator

import numpy as np

from libero_ivra.sim.simulator import simulator_models

#: The compiled model's fields that LIBERO and robosuite write while resetting and stepping: the
#: placement writes fixture poses (``BDDLBaseDomain._reset_internal``); LIBERO's
#: ``set_visualization`` toggles site alphas (a stove's burner: 1 - alpha, which drifts over
#: episodes) and robosuite's ``visualize`` colours the gripper sites. No other field is written.
WRITTEN_MODEL_FIELDS = ("body_pos", "body_quat", "site_rgba")


@contextlib.contextmanager
def recording_compiled_fields() -> Iterator[list[dict[str, np.ndarray]]]:
    """While active, each scene robosuite compiles (``MjSim.from_xml_string``) leaves its
    ``WRITTEN_MODEL_FIELDS``, as compiled, in the list this yields (an env's constructor compiles its scene once)."""
    from robosuite.utils.binding_utils import MjSim

    original = MjSim.__dict__["from_xml_string"]
    recorded: list[dict[str, np.ndarray]] = []

    def from_xml_string(cls, xml):
        sim = original.__func__(cls, xml)
        recorded.append({name: getattr(sim.model, name).copy() for name in WRITTEN_MODEL_FIELDS})
        return sim

    MjSim.from_xml_string = classmethod(from_xml_string)
    try:
        yield recorded
    finally:
        MjSim.from_xml_string = original


class SceneResets:
    """The resets of one task env (a LIBERO ``OffScreenRenderEnv``, just built from a scene whose
    ``WRITTEN_MODEL_FIELDS`` were ``compiled``, see :func:`recording_compiled_fields`)."""

    def __init__(self, env, simulator: str, compiled: dict[str, np.ndarray]) -> None:
        self.env = env
        self._inner = env.env  # the robosuite environment inside LIBERO's wrapper
        self._simulator = simulator
        self._compiled = compiled  # every hard reset of a task env compiles the same XML
        # One scene load's property samplers: the env was just built, which loaded the scene once.
        self._property_samplers = tuple(self._inner.object_property_initializers)
        self._loads = 1  # scene loads of the reference env before the next reset
        self._stream: Hashable = None
        self._before: dict[int, tuple[tuple, int]] = {}  # reset index -> (RNG state, loads) before it
        self._next = 0  # the index of the next reset on the stream

    def seek(self, stream: Hashable, start: Callable[[], None], n: int, loads: int = 1) -> None:
        """Put the global RNG where a freshly built env's reset ``n`` (0-based) of ``stream`` finds it.

        ``start`` puts the RNG at the beginning of ``stream`` (its state right after the env's
        constructor in the reference loop); the resets before ``n`` are replayed from the nearest
        state already reached on that stream, so the result depends on ``(stream, n)`` alone.
        ``loads``: the scene loads of the reference env at the stream's start (1: just built).
        """
        if stream != self._stream:
            self._stream, self._before = stream, {}
        reached = max((i for i in self._before if i <= n), default=None)
        if reached is None:
            start()
            self._loads, reached = loads, 0
        else:
            state, self._loads = self._before[reached]
            np.random.set_state(state)
        for i in range(reached, n):
            self._remember(i)
            self._until_placed(self._sample)
        self._remember(n)
        self._next = n

    def replay(self, n: int) -> None:
        """Draw from the global RNG, as it is now, what the first ``n`` resets of a freshly built env draw."""
        self._stream, self._before, self._loads = None, {}, 1
        for _ in range(n):
            self._until_placed(self._sample)

    def reset(self, hard: bool) -> None:
        """Reset the env as LIBERO's hard reset does: by that reset itself (``hard``), or by the fast one."""
        if hard:
            self._hard_reset()
        else:
            self._until_placed(self._soft_reset)
        if self._stream is not None:
            self._next += 1
            self._remember(self._next)

    def _remember(self, i: int) -> None:
        self._before.setdefault(i, (np.random.get_state(), self._loads))

    def _until_placed(self, attempt: Callable[[], None]) -> None:
        """One reset: attempts until the placement succeeds, each a scene load in LIBERO's loop."""
        from robosuite.utils.errors import RandomizationError

        while True:
            self._loads += 1
            self._restore_scene()
            try:
                attempt()
                return
            except RandomizationError:
                continue

    def _restore_scene(self) -> None:
        """What a scene load renews: the compiled model's written fields, and one more set of property samplers."""
        model = self._inner.sim.model
        for name, value in self._compiled.items():
            getattr(model, name)[:] = value
        self._restore_property_samplers()

    def _restore_property_samplers(self) -> None:
        self._inner.object_property_initializers = list(self._property_samplers) * self._loads

    def _zero_gripper_actions(self) -> None:
        for robot in self._inner.robots:
            robot.gripper.current_action = np.zeros(robot.gripper.dof)

    def _forward_as_built(self) -> None:
        """The forward passes of a hard reset's new sim (``_initialize_sim``) and render context."""
        self._inner.sim.forward()
        self._inner.sim.forward()

    def _sample(self) -> None:
        """LIBERO's sampling step alone: the draws of a reset, leaving the sim in a sampled state."""
        self._inner.sim.reset()
        self._inner._reset_internal()

    def _soft_reset(self) -> None:
        """robosuite's ``MujocoEnv.reset`` (environments/base.py) on the compiled scene, its forward passes included.

        A forward pass writes ``qacc_warmstart`` (where the constraint solver starts next), so the
        two a hard reset makes before ``_reset_internal`` are made here too: ``_initialize_sim``'s
        and the new render context's (``MjRenderContext.__init__``). The observables keep their
        sensors (a hard reset gives them new ones bound to its new objects).
        """
        inner = self._inner
        self._zero_gripper_actions()
        inner.sim.reset()
        self._forward_as_built()
        inner._reset_internal()
        inner.sim.forward()
        inner._obs_cache = {}
        inner.visualize(vis_settings={vis: False for vis in inner._visualizations})
        inner._get_observations(force_update=True)

    def _hard_reset(self) -> None:
        """LIBERO's reset itself, given the reference env's sampler list (each load appends one set)."""
        inner = self._inner
        self._restore_property_samplers()
        with simulator_models(self._simulator):
            self.env.reset()  # ControlEnv.reset: retries the whole hard reset after a RandomizationError
        if self._property_samplers:  # each attempt appended one set; without samplers the count decides nothing
            self._loads = len(inner.object_property_initializers) // len(self._property_samplers)
