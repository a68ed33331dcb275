"""The protocols: how a policy meets the simulator (rendering, cameras, settle phase, step limits,
scene layouts, simulator version, robot state), read from a preset's ``[protocol]`` table."""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, fields
from typing import TYPE_CHECKING, Any

from libero_ivra.errors import UserError
from libero_ivra.presets.reading import (MAX_IMAGE_SIZE, MAX_SEED, MAX_STEPS, MAX_WAIT_STEPS, check_keys, check_range,
                                         typed)

if TYPE_CHECKING:
    from libero_ivra.presets.suite import Suite

#: Cameras every LIBERO scene defines (its arenas add ``agentview`` and ``galleryview``, the Panda
#: robot ``robot0_eye_in_hand`` and ``robot0_robotview``); other views exist in some scenes only.
CAMERAS = ("agentview", "galleryview", "robot0_eye_in_hand", "robot0_robotview")
LAYOUTS = ("reference", "first")  # see libero_ivra/sim/layouts.py
REFERENCE_LOOPS = ("openvla", "flower", "lerobot")
SIMULATORS = ("robosuite-1.4.1", "robosuite-1.4.0")  # see libero_ivra/sim/simulator.py
#: Where a LIBERO-Plus task's instruction comes from (libero_ivra/sim/liberoplus.py): its BDDL's
#: ``(:language ...)`` (clean), or the words of its file name, as the reference's task list builds
#: it for every non-language task (upstream issues #46 and #64: "... view 0 0 100 2 352 initstate 0").
INSTRUCTION_SOURCES = ("bddl", "file_name")
#: How ``reference`` layouts are replayed (sim/resets.py): revision 2 counts LIBERO's scene loads,
#: each of which adds one more set of property samplers that every later reset draws from; revision
#: 1 drew one set per reset, which gives other layouts from trial 1 on wherever a scene has such
#: samplers (e.g. libero_spatial task 4). Not a preset setting: the revision this version runs.
LAYOUT_REPLAY = 2
# Runs recorded before these settings existed seeded every reset on the installed robosuite, and
# replayed reference layouts with revision 1.
RECORDED_BEFORE_SETTINGS = {"layouts": "first", "reference_loop": "openvla", "simulator": "robosuite-1.4.0",
                            "layout_replay": 1}
#: Robot-state observations a protocol can hand a policy (robosuite's proprioception observables
#: of the Panda, by their observation names; every LIBERO scene has them).
#: ``controller_ee_ori_mat`` is no observable: the arm controller's grip-site rotation matrix
#: (``robots[0].controller.ee_ori_mat``, 3 x 3), which LeRobot's LiberoEnv hands X-VLA as
#: ``robot_state.eef.mat`` (``lerobot@v0.4.4:src/lerobot/envs/libero.py:255``).
STATE_KEYS = ("robot0_joint_pos", "robot0_joint_pos_cos", "robot0_joint_pos_sin", "robot0_joint_vel",
              "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "robot0_gripper_qvel",
              "controller_ee_ori_mat")
#: How the arm takes its 7-D actions after the settle phase: ``delta`` (robosuite's OSC default,
#: LIBERO's) or ``absolute`` targets (``controller.use_delta = False`` after the settle steps, which
#: run as delta commands; LeRobot's ``--env.control_mode=absolute``, envs/libero.py:296-317).
CONTROLS = ("delta", "absolute")

@dataclass(frozen=True)
class Protocol:
    """How the environment is presented to a policy (rendering, settle phase, limits)."""

    #: The render size: a side (square, as every shipped protocol), or ``(height, width)`` where a
    #: protocol renders H x W (LeRobot's ``observation_height`` / ``observation_width``).
    image_size: int | tuple[int, int]
    cameras: tuple[str, ...]
    rotate_180: bool
    wait_steps: int
    wait_action: tuple[float, ...]
    max_steps: int | None = None  # overrides the suite's max steps when set
    env_seed: int = 0  # the reference loop's seed: env.seed(0) (OpenVLA), seed_everything(0) (FLOWER)
    layouts: str = "reference"  # "reference": trial k gets the reference loop's layout; "first": trial 0's
    reference_loop: str = "openvla"  # whose eval loop "reference" reproduces: "openvla", "flower" or "lerobot"
    simulator: str = "robosuite-1.4.0"  # the robosuite the reference ran on
    #: Robot-state observations handed to the policy with the frames (read at the same step), by
    #: robosuite name, e.g. ``("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")``.
    state: tuple[str, ...] = ()
    #: The replay revision of ``reference`` layouts (``LAYOUT_REPLAY``; stored runs may hold an older one).
    layout_replay: int = LAYOUT_REPLAY
    #: Step limits per benchmark (``(("libero_spatial", 280), ...)``) that replace the suite's, for
    #: protocols whose limits differ from OpenVLA's per suite (LeRobot's LiberoEnv); a LIBERO-PRO
    #: variant takes its base suite's. ``max_steps``, when set, wins over both.
    suite_max_steps: tuple[tuple[str, int], ...] = ()
    #: ``CONTROLS``: the arm's action interpretation after the settle phase.
    control: str = "delta"
    #: A LIBERO-Plus task's instruction: ``INSTRUCTION_SOURCES``; other suites ignore it.
    instruction_source: str = "bddl"

    def __post_init__(self) -> None:
        for name, value, allowed in (("layouts", self.layouts, LAYOUTS), ("reference_loop", self.reference_loop, REFERENCE_LOOPS),
                                     ("simulator", self.simulator, SIMULATORS), ("control", self.control, CONTROLS),
                                     ("instruction_source", self.instruction_source, INSTRUCTION_SOURCES)):
            if value not in allowed:
                raise ValueError(f"{name} must be one of {', '.join(allowed)}, got {value!r}")

    @property
    def render_shape(self) -> tuple[int, int]:
        """The rendered frame's ``(height, width)``."""
        return (self.image_size, self.image_size) if isinstance(self.image_size, int) else self.image_size

    def to_dict(self) -> dict[str, Any]:
        return {
            "image_size": self.image_size if isinstance(self.image_size, int) else list(self.image_size),
            "cameras": list(self.cameras),
            "rotate_180": self.rotate_180,
            "wait_steps": self.wait_steps,
            "wait_action": list(self.wait_action),
            "max_steps": self.max_steps,
            "env_seed": self.env_seed,
            "layouts": self.layouts,
            "reference_loop": self.reference_loop,
            "simulator": self.simulator,
            # Stated only when a policy reads robot state, so protocols without it keep their hashes.
            **({"state": list(self.state)} if self.state else {}),
            # Reference layouts of another replay revision are other layouts: another protocol.
            **({"layout_replay": self.layout_replay} if self.layouts == "reference" else {}),
            # Stated only when set, so protocols without it keep their hashes.
            **({"suite_max_steps": {k: v for k, v in self.suite_max_steps}} if self.suite_max_steps else {}),
            # Stated only when absolute, so delta protocols keep their hashes.
            **({"control": self.control} if self.control != "delta" else {}),
            **({"instruction_source": self.instruction_source} if self.instruction_source != "bddl" else {}),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Protocol":
        """The inverse of ``to_dict`` (a stored run's protocol; one stored before the layout and
        simulator settings existed ran as ``RECORDED_BEFORE_SETTINGS`` says)."""
        size = d["image_size"]
        return cls(**{**RECORDED_BEFORE_SETTINGS, **d, "image_size": size if isinstance(size, int) else tuple(size),
                      "cameras": tuple(d["cameras"]), "wait_action": tuple(d["wait_action"]),
                      "state": tuple(d.get("state", ())),
                      "suite_max_steps": tuple(sorted(d.get("suite_max_steps", {}).items()))})

    def max_steps_for(self, suite: "Suite") -> int:
        """The step limit of ``suite`` under this protocol: ``max_steps``, else the per-suite table, else the suite's."""
        if self.max_steps:
            return self.max_steps
        return dict(self.suite_max_steps).get(suite.checkpoint_suite, suite.max_steps)

    @property
    def settings(self) -> dict[str, str]:
        """The scene layout and simulator settings."""
        return {"layouts": self.layouts, "reference_loop": self.reference_loop, "simulator": self.simulator}

    @property
    def settings_text(self) -> str:
        """E.g. ``layouts reference (openvla loop), simulator robosuite-1.4.1``."""
        loop = f" ({self.reference_loop} loop)" if self.layouts == "reference" else ""
        if self.layouts == "reference" and self.layout_replay != LAYOUT_REPLAY:
            loop = f" ({self.reference_loop} loop, replay revision {self.layout_replay})"
        return f"layouts {self.layouts}{loop}, simulator {self.simulator}"


#: The ``[protocol]`` fields a preset must give; every other field has a default (``Protocol``'s).
REQUIRED_FIELDS = tuple(f.name for f in fields(Protocol) if f.default is MISSING)
#: The ``[protocol]`` fields a preset may give (``layout_replay`` is this version's, never a preset's).
PRESET_FIELDS = tuple(f.name for f in fields(Protocol) if f.name != "layout_replay")


def read_protocol(p: dict[str, Any], what: str) -> Protocol:
    """A preset's ``[protocol]`` table, every field type-checked (and its values by ``Protocol``); the
    required fields it lacks are named all at once."""
    check_keys(p, PRESET_FIELDS, f"{what}: [protocol]")
    missing = [name for name in REQUIRED_FIELDS if name not in p]
    if missing:
        raise UserError(f"{what}: [protocol] lacks {', '.join(missing)} (required: {', '.join(REQUIRED_FIELDS)}; "
                        "`libero-ivra preset show openvla` prints a whole preset to start from)")
    suite_steps = typed(p, "suite_max_steps", dict, what, default={})
    for bench, steps in suite_steps.items():
        if not isinstance(steps, int) or isinstance(steps, bool) or not 1 <= steps <= MAX_STEPS:
            raise UserError(f"{what}: suite_max_steps.{bench} must be an integer from 1 to {MAX_STEPS}, got {steps!r}")
    cameras = typed(p, "cameras", list, what)
    if not cameras or any(c not in CAMERAS for c in cameras) or len(set(cameras)) != len(cameras):
        raise UserError(f"{what}: cameras must be a non-empty list of {', '.join(CAMERAS)}, each at most once, "
                        f"got {cameras!r}")
    state = typed(p, "state", list, what, default=[])
    if any(k not in STATE_KEYS for k in state) or len(set(state)) != len(state):
        raise UserError(f"{what}: state must list distinct robot observations of {', '.join(STATE_KEYS)}, got {state!r}")
    wait_action = typed(p, "wait_action", list, what)
    if len(wait_action) != 7 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                                        for x in wait_action):
        raise UserError(f"{what}: wait_action must be 7 finite numbers, got {wait_action!r}")
    max_steps = p.get("max_steps")
    try:
        return Protocol(
            image_size=_image_size(p, what),
            cameras=tuple(cameras),
            rotate_180=typed(p, "rotate_180", bool, what),
            wait_steps=check_range(typed(p, "wait_steps", int, what, minimum=0), 0, MAX_WAIT_STEPS, "wait_steps"),
            wait_action=tuple(float(x) for x in wait_action),
            max_steps=None if max_steps is None else check_range(typed(p, "max_steps", int, what, minimum=1),
                                                                 1, MAX_STEPS, "max_steps"),
            env_seed=check_range(typed(p, "env_seed", int, what, default=0), 0, MAX_SEED, "env_seed"),
            layouts=typed(p, "layouts", str, what, default="reference"),
            reference_loop=typed(p, "reference_loop", str, what, default="openvla"),
            simulator=typed(p, "simulator", str, what, default="robosuite-1.4.0"),
            state=tuple(state),
            suite_max_steps=tuple(sorted(suite_steps.items())),
            control=typed(p, "control", str, what, default="delta"),
            instruction_source=typed(p, "instruction_source", str, what, default="bddl"),
        )
    except ValueError as e:
        raise UserError(f"{what}: {e}") from None


def _image_size(p: dict[str, Any], what: str) -> int | tuple[int, int]:
    """``image_size``: a side from 1 to ``MAX_IMAGE_SIZE``, or ``[height, width]`` of two such."""
    value = p.get("image_size")
    if not isinstance(value, list):
        return check_range(typed(p, "image_size", int, what, minimum=1), 1, MAX_IMAGE_SIZE, "image_size")
    try:
        if len(value) != 2:
            raise ValueError
        return tuple(check_range(v, 1, MAX_IMAGE_SIZE, "image_size") for v in value)
    except ValueError:
        raise UserError(f"{what}: image_size [height, width] must be two integers from 1 to {MAX_IMAGE_SIZE}, "
                        f"got {value!r}") from None
