"""What the simulator golden data records: a compiled LIBERO scene and a fixed-action trajectory.

Shared by ``tests/fixtures/robosuite141/make_golden.py`` (run once on a real robosuite 1.4.1)
and ``tests/test_simulator.py`` (the emulation on the installed 1.4.0).
"""

from __future__ import annotations

import contextlib
import io
import os

SUITE, TASK = "libero_goal", 0
OPEN = [0.0] * 6 + [-1.0]  # the settle action
TILT = [0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0]  # down while pitching: the wrist link hits the scene within 10 steps
CLOSE = [0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]  # forward, gripper closing (its action state starts at zero per reset)
EPISODES = ((0, [OPEN] * 10 + [TILT] * 20), (1, [CLOSE] * 10))


def task_env(make_env):
    """The scene's env and its fixed initial states; ``make_env(**kwargs)`` builds an OffScreenRenderEnv."""
    from libero.libero import benchmark, get_libero_path

    with contextlib.redirect_stdout(io.StringIO()):
        suite = benchmark.get_benchmark_dict()[SUITE]()
    task = suite.get_task(TASK)
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    env = make_env(bddl_file_name=bddl, camera_heights=64, camera_widths=64, camera_names=["agentview"])
    return env, suite.get_task_init_states(TASK)


def describe_model(model) -> dict:
    """The compiled MjModel's structure: counts, geoms (names, types, collision bits), masses, limits."""
    import mujoco

    def names(kind, n):
        return [mujoco.mj_id2name(model, kind, i) for i in range(n)]

    return {
        "counts": {k: int(getattr(model, k)) for k in ("nbody", "ngeom", "njnt", "nq", "nv", "nu", "nmesh", "nsite", "ncam")},
        "geom_names": names(mujoco.mjtObj.mjOBJ_GEOM, model.ngeom),
        "geom_type": model.geom_type.tolist(),
        "geom_contype": model.geom_contype.tolist(),
        "geom_conaffinity": model.geom_conaffinity.tolist(),
        "geom_group": model.geom_group.tolist(),
        "geom_bodyid": model.geom_bodyid.tolist(),
        "body_names": names(mujoco.mjtObj.mjOBJ_BODY, model.nbody),
        "body_mass": model.body_mass.tolist(),
        "body_inertia": model.body_inertia.tolist(),
        "jnt_limited": model.jnt_limited.tolist(),
        "jnt_range": model.jnt_range.tolist(),
        "actuator_ctrllimited": model.actuator_ctrllimited.tolist(),
        "actuator_ctrlrange": model.actuator_ctrlrange.tolist(),
        "actuator_forcelimited": model.actuator_forcelimited.tolist(),
    }


def trajectory(env, init_states, reset) -> dict:
    """qpos every 10 steps along two episodes of fixed actions (the second after a reset, as trials follow)."""
    out = {}
    for trial, actions in EPISODES:
        env.seed(0)
        reset()
        env.set_init_state(init_states[trial])
        qpos = []
        for t, action in enumerate(actions, 1):
            env.step(action)
            if t % 10 == 0:
                qpos.append(env.env.sim.data.qpos.tolist())
        out[f"trial{trial}"] = qpos
    return out


def record(make_env, simulator_context=contextlib.nullcontext, steps: bool = True) -> dict:
    """The compiled scene (as the env's constructor built it) and, with ``steps``, the trajectory."""
    with simulator_context():
        env, init_states = task_env(make_env)
    try:
        out = {"model": describe_model(env.env.sim.model._model)}
        if steps:
            def reset():
                with simulator_context():
                    env.reset()

            out["trajectory"] = trajectory(env, init_states, reset)
        return out
    finally:
        env.close()

