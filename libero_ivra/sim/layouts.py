"""Scene layouts per trial: which fixture placement each trial's episode starts from.

LIBERO's hard ``reset()`` rebuilds the scene and samples the poses of the fixtures (cabinets,
racks, stoves: bodies without joints) into ``model.body_pos``/``body_quat``; every draw comes
from NumPy's global RNG (``np.random.uniform``/``randn``/``randint`` in LIBERO's and robosuite's
placement samplers, robosuite's robot init noise). ``set_init_state`` then restores objects and
robot but not the fixtures, so a trial's layout is decided by the global RNG state at its reset.

``layouts = "first"``: ``env.seed(env_seed)`` before every reset; every trial gets the layout of
the first reset after seeding.

``layouts = "reference"``: trial k gets the layout the preset's reference loop gives trial k.
Before trial k's reset the global RNG is put where that loop has it, by replaying the resets
before it (``SceneResets.seek``: LIBERO's sampling step alone, ~15 ms instead of a ~2 s rebuild,
drawing exactly what a hard reset draws, from the nearest state already reached). The episode
itself then starts with a real reset, so the result depends on the episode key alone (never on
workers, batch, resume or order).
- ``reference_loop = "openvla"`` (run_libero_eval.py): each task env gets ``env.seed(0)`` once
  at creation, then ``reset(); set_init_state(init[k])`` for k = 0, 1, ...: seed, replay k resets.
- ``reference_loop = "flower"`` (flower_eval_libero.py): ``seed_everything(0)`` once, then per
  task in suite order: build the env (its constructor resets once), ``reset(); set_init_state``
  for each of ``n_eval`` trials; the env is never seeded. The RNG state after task t's
  constructor is shipped per suite (``layout_streams/flower_<suite>.npz``, made by
  ``benchmarks/make_layout_streams.py``); trial k restores it and replays k resets.
  Assumed, not checkable without the reference's model: nothing else in that process draws from
  NumPy's global RNG (the policy samples with torch). ``n_eval`` is 50, every fixed initial
  state; the script's shipped config runs 20, which gives other layouts from task 1 on.
- ``reference_loop = "lerobot"`` (``lerobot-eval`` at its default ``eval.batch_size`` = ``n_episodes``
  = 50, ``lerobot@v0.4.4:src/lerobot/scripts/lerobot_eval.py:333-338``, ``envs/libero.py:236-320``):
  trial k runs in env k of one vector env; that env was built (one scene load) and reset once by
  ``_make_envs_task``, then ``env.seed(env_seed + k); reset()``: trial k is the first reset after
  that seed, drawing with two scene loads. Assumed: the constructor's reset needed no placement retry.
A replay counts LIBERO's scene loads: each appends one more set of open/close and turn-on/off
samplers, so the k-th reset of a fresh env draws k + 1 sets (``resets.py``).
Neither episode steps nor ``set_init_state`` draw from the RNG (``tests/test_layouts.py``).
"""

from __future__ import annotations

from importlib import resources

import numpy as np

from libero_ivra.errors import UserError
from libero_ivra.presets import LAYOUT_REPLAY
from libero_ivra.sim.resets import SceneResets

FLOWER_N_EVAL = 50
#: Scene loads of a LeRobot LIBERO env before an episode's reset: its construction and the reset
#: ``LiberoEnv._make_envs_task`` makes right after it.
LEROBOT_LOADS = 2


def flower_stream_file(benchmark: str):
    return resources.files("libero_ivra.sim").joinpath("layout_streams", f"flower_{benchmark}.npz")


_STREAM_FIELDS = ("keys", "pos", "has_gauss", "cached_gaussian")


def _flower_stream_states(benchmark: str, n_tasks: int | None = None) -> dict[str, np.ndarray]:
    """The shipped per-task RNG states of ``benchmark``, checked whole; a missing or damaged file is a UserError."""
    path = flower_stream_file(benchmark)
    make = f"'python benchmarks/make_layout_streams.py {benchmark}'"
    if not path.is_file():
        raise UserError(f"no FLOWER layout stream for {benchmark}: make it with {make}, "
                        "or use a preset with layouts = \"first\"")
    try:
        with path.open("rb") as f, np.load(f) as d:
            states = {k: d[k] for k in _STREAM_FIELDS}
        tasks = len(states["keys"])
        if states["keys"].shape != (tasks, 624) or any(states[k].shape != (tasks,) for k in _STREAM_FIELDS[1:]):
            raise ValueError("inconsistent array shapes")
        if n_tasks is not None and tasks < n_tasks:
            raise ValueError(f"{tasks} task states for {n_tasks} tasks")
    except Exception as e:  # noqa: BLE001 - a truncated zip, missing arrays, wrong shapes: the same fix
        raise UserError(f"the FLOWER layout stream {path.name} is damaged ({type(e).__name__}: {e}); "
                        f"reinstall libero-ivra or make it again with {make}") from None
    return states


def check_layout_stream(protocol, benchmark: str, n_tasks: int) -> None:
    """Refuse, before anything runs, reference layouts whose shipped stream is missing or damaged."""
    if protocol.layouts == "reference" and protocol.reference_loop == "flower":
        _flower_stream_states(benchmark, n_tasks)


def _flower_task_state(benchmark: str, task_id: int) -> tuple:
    d = _flower_stream_states(benchmark)
    return ("MT19937", d["keys"][task_id].copy(), int(d["pos"][task_id]), int(d["has_gauss"][task_id]),
            float(d["cached_gaussian"][task_id]))


def place_rng(resets: SceneResets, protocol, benchmark: str, task_id: int, trial: int) -> None:
    """Put NumPy's global RNG where the protocol's layout setting wants it for trial ``trial``'s reset."""
    if protocol.layouts == "reference" and protocol.layout_replay != LAYOUT_REPLAY:
        raise UserError(f"this run's reference layouts were replayed by revision {protocol.layout_replay}, which "
                        "drew one set of LIBERO's property samplers per reset; they cannot be reproduced, run it again")
    seed = protocol.env_seed
    if protocol.layouts == "first":
        resets.seek(("seed", seed), lambda: resets.env.seed(seed), 0)
    elif protocol.reference_loop == "openvla":
        resets.seek(("seed", seed), lambda: resets.env.seed(seed), trial)
    elif protocol.reference_loop == "lerobot":
        resets.seek(("lerobot", seed + trial), lambda: resets.env.seed(seed + trial), 0, loads=LEROBOT_LOADS)
    else:
        resets.seek(("flower", benchmark, task_id), lambda: np.random.set_state(_flower_task_state(benchmark, task_id)),
                    trial)


def flower_stream(protocol, task_envs, n_eval: int = FLOWER_N_EVAL) -> dict[str, np.ndarray]:
    """Replay flower_eval_libero.py's RNG stream over a suite: the state after each task env's constructor.

    ``task_envs`` yields, in suite order, a builder of each task's env (whose constructor resets
    once): the caller builds the envs, so the layouts stand below the env module."""
    states = []
    np.random.seed(protocol.env_seed)  # seed_everything(0)
    for build in task_envs:
        env = build()  # its constructor resets once
        try:
            states.append(np.random.get_state())
            env.replay_resets(n_eval)
        finally:
            env.close()
    return {
        "keys": np.stack([s[1] for s in states]).astype(np.uint32),
        "pos": np.array([s[2] for s in states], dtype=np.int64),
        "has_gauss": np.array([s[3] for s in states], dtype=np.int64),
        "cached_gaussian": np.array([s[4] for s in states], dtype=np.float64),
        "seed": np.array(protocol.env_seed), "n_eval": np.array(n_eval),
    }
