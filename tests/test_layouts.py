"""Scene layouts per trial: with ``layouts = "reference"`` trial k starts from the reference loop's
trial-k scene, bit for bit, whatever ran before it in the env; ``"first"`` gives every trial trial 0's."""

import contextlib
import io
import os
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from libero_ivra.presets import load_policy_preset
from libero_ivra.sim.layouts import flower_stream_file
from libero_ivra.sim.libero_env import LiberoTaskEnv
from libero_ivra.sim.simulator import simulator_models

BENCHMARK, TASK = "libero_goal", 0  # three fixtures: wooden cabinet, flat stove, wine rack


def _reference_env(protocol):
    """The task env exactly as the reference scripts build it (default cameras, the protocol's size)."""
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    with contextlib.redirect_stdout(io.StringIO()):
        suite = benchmark.get_benchmark_dict()[BENCHMARK]()
    task = suite.get_task(TASK)
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    with simulator_models(protocol.simulator):
        env = OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=protocol.image_size, camera_widths=protocol.image_size)
    return env, suite.get_task_init_states(TASK)


def _frames(obs, protocol):
    return {cam: obs[f"{cam}_image"][::-1, ::-1] if protocol.rotate_180 else obs[f"{cam}_image"] for cam in protocol.cameras}


def _fixture_poses(env):
    inner = env.env
    ids = [inner.sim.model.body_name2id(f.root_body) for f in inner.fixtures_dict.values()]
    return np.concatenate([inner.sim.model.body_pos[ids], inner.sim.model.body_quat[ids]], axis=1)


def _reference_loop(protocol, trials, seed_first):
    """Frames and fixture poses of trials 0..trials-1 as the reference loop runs them, one after another."""
    env, init_states = _reference_env(protocol)
    try:
        seed_first(env)
        out = []
        for k in range(trials):
            with simulator_models(protocol.simulator):
                env.reset()
            obs = env.set_init_state(init_states[k])
            out.append((_frames(obs, protocol), _fixture_poses(env)))
            for _ in range(2):  # an episode's steps draw nothing from the RNG (tested below)
                env.step(list(protocol.wait_action))
        return out
    finally:
        env.close()


def _ours(protocol, order, rng_checks=None):
    """Our env's first frames and fixture poses for the trials in ``order``, one env for all."""
    env = LiberoTaskEnv(BENCHMARK, TASK, protocol)
    try:
        out = {}
        for k in order:
            out[k] = (env.start(k), _fixture_poses(env._env))
            before = np.random.get_state()
            env.step(np.asarray([0.5, 0, 0, 0, 0, 0, 1.0]))
            env._env.set_init_state(env.init_states[k])
            after = np.random.get_state()
            if rng_checks is not None:
                rng_checks.append(np.array_equal(before[1], after[1]) and before[2:] == after[2:])
        return out
    finally:
        env.close()


def _assert_same_frames(a, b):
    assert a.keys() == b.keys()
    for cam in a:
        assert a[cam].dtype == b[cam].dtype and np.array_equal(a[cam], b[cam]), cam


@pytest.fixture(scope="module")
def openvla_reference():
    """run_libero_eval.py: env.seed(0) once per task env, then reset + set_init_state(init[k])."""
    protocol = load_policy_preset("openvla").protocol
    return _reference_loop(protocol, 3, lambda env: env.seed(0))


def test_openvla_reference_first_frames_are_the_reference_loops(openvla_reference):
    rng_checks = []
    ours = _ours(load_policy_preset("openvla").protocol, [2, 0, 1], rng_checks)  # out of order: each trial stands alone
    for k in range(3):
        _assert_same_frames(ours[k][0], openvla_reference[k][0])
        assert np.array_equal(ours[k][1], openvla_reference[k][1])
    moved = np.linalg.norm(openvla_reference[1][1][:, :3] - openvla_reference[0][1][:, :3], axis=1)
    assert moved.max() > 0.005  # the fixtures do move between trials (about 1-2 cm)
    assert rng_checks == [True] * 3  # episode steps and set_init_state draw nothing from the RNG


def test_flower_reference_first_frames_are_the_reference_loops():
    """flower_eval_libero.py: seed_everything(0) once, the env built after it and never seeded."""
    protocol = load_policy_preset("flower").protocol
    np.random.seed(0)
    reference = _reference_loop(protocol, 2, lambda env: None)
    ours = _ours(protocol, [1, 0])
    for k in (0, 1):
        _assert_same_frames(ours[k][0], reference[k][0])
        assert np.array_equal(ours[k][1], reference[k][1])


def test_first_layouts_give_every_trial_the_first_layout(openvla_reference):
    protocol = replace(load_policy_preset("openvla").protocol, layouts="first")
    ours = _ours(protocol, [1])
    assert np.array_equal(ours[1][1], openvla_reference[0][1])
    assert not np.array_equal(ours[1][1], openvla_reference[1][1])


def test_shipped_flower_stream_replays_the_reference_stream():
    """The shipped state after task 1's constructor: seed 0, task 0's env and its 50 resets, task 1's env."""
    protocol = load_policy_preset("flower").protocol
    with flower_stream_file(BENCHMARK).open("rb") as f, np.load(f) as shipped:
        keys, pos = shipped["keys"].copy(), shipped["pos"].copy()
        assert int(shipped["n_eval"]) == 50 and int(shipped["seed"]) == 0
    np.random.seed(0)
    for task in (0, 1):
        env = LiberoTaskEnv(BENCHMARK, task, protocol)
        state = np.random.get_state()
        assert np.array_equal(state[1], keys[task]) and state[2] == pos[task]
        env.replay_resets(50)
        env.close()


def test_flower_stream_missing_for_a_suite_is_a_user_error(monkeypatch):
    from libero_ivra.errors import UserError
    from libero_ivra.sim import layouts

    monkeypatch.setattr(layouts, "flower_stream_file", lambda b: flower_stream_file("libero_nonexistent"))
    protocol = load_policy_preset("flower").protocol
    from_start = SimpleNamespace(seek=lambda stream, start, n: start())  # a task env's resets, without the env
    with pytest.raises(UserError, match="no FLOWER layout stream for libero_goal: make it with"):
        layouts.place_rng(from_start, protocol, BENCHMARK, 0, 0)
