"""Absolute end-effector control (``control = "absolute"``, the X-VLA preset) in the real simulator.

One task env serves every test (module fixture): after the settle steps the controller takes
absolute targets, an absolute target moves the end effector where commanded, and the next
episode after a fast reset (controller mode and targets restored) equals the same episode after
LIBERO's hard reset, bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest

from libero_ivra.policies.xvla.actions import mat2quat, quat2axisangle
from libero_ivra.presets import load_policy_preset
from libero_ivra.run.pool import EnvSlot
from libero_ivra.spec import EpisodeKey

TARGET_STEPS = 40
EPISODE_STEPS = 12
OFFSET = np.array([0.06, 0.0, -0.04])  # metres from the settled pose


def controller(slot: EnvSlot):
    return slot._env._env.env.robots[0].controller


def absolute(pos: np.ndarray, mat: np.ndarray, gripper: float = -1.0) -> np.ndarray:
    return np.concatenate([pos, quat2axisangle(mat2quat(mat)).astype(np.float64), [gripper]])


def episode(slot: EnvSlot, trial: int, hard: bool) -> dict:
    """Start ``trial`` (fast or hard reset), then absolute targets around the settled pose."""
    slot.hard_reset = hard
    if slot._env is not None:
        slot._env.hard_reset = hard
    start = slot.start(EpisodeKey("libero_goal", 0, trial), observe=True)
    assert start.error is None, start.error
    frames = start.frames
    out = {"use_delta": controller(slot).use_delta, "pos0": frames["robot0_eef_pos"].copy(),
           "mat0": frames["controller_ee_ori_mat"].copy(), "agentview": frames["agentview"].copy(), "states": []}
    sim = slot._env._env.env.sim
    for k in range(EPISODE_STEPS):
        target = out["pos0"] + OFFSET * (k + 1) / EPISODE_STEPS
        step = slot.step(absolute(target, out["mat0"], 1.0 if k % 4 < 2 else -1.0), observe=k == EPISODE_STEPS - 1)
        assert step.error is None, step.error
        out["states"].append(sim.get_state().flatten().copy())
    out["last"] = {k: np.array(v) for k, v in step.frames.items()}
    return out


@pytest.fixture(scope="module")
def runs():
    slot = EnvSlot(load_policy_preset("xvla").protocol)
    try:
        # A target the arm can reach: held for TARGET_STEPS, from trial 0's settled pose.
        start = slot.start(EpisodeKey("libero_goal", 0, 0), observe=True)
        assert start.error is None, start.error
        pos0, mat0 = start.frames["robot0_eef_pos"].copy(), start.frames["controller_ee_ori_mat"].copy()
        mode = controller(slot).use_delta
        for k in range(TARGET_STEPS):
            reached = slot.step(absolute(pos0 + OFFSET, mat0), observe=k == TARGET_STEPS - 1).frames
        target = {"pos0": pos0, "mat0": mat0, "use_delta": mode, "pos": reached["robot0_eef_pos"],
                  "mat": reached["controller_ee_ori_mat"]}
        # The controller is left in absolute mode with a goal elsewhere: the fast reset must undo both.
        fast = episode(slot, 1, hard=False)
        hard = episode(slot, 1, hard=True)
    finally:
        slot.close()
    return {"target": target, "fast": fast, "hard": hard}


def test_settle_steps_are_deltas_then_the_controller_takes_absolute_targets(runs):
    t = runs["target"]
    assert t["use_delta"] is False and runs["fast"]["use_delta"] is False and runs["hard"]["use_delta"] is False
    # The settle action [0, ..., 0, -1] as an absolute target would be the world origin: the arm stayed put.
    assert np.linalg.norm(t["pos0"]) > 0.3


def test_an_absolute_target_moves_the_end_effector_where_commanded(runs):
    t = runs["target"]
    goal = t["pos0"] + OFFSET
    assert np.linalg.norm(t["pos"] - goal) < 0.01, (t["pos"], goal)  # within 1 cm of the target
    assert np.linalg.norm(t["pos"] - t["pos0"]) > 0.06  # and it moved there (7 cm away)
    # The commanded orientation (the settled one) is held: under 3 degrees of drift.
    relative = t["mat"] @ t["mat0"].T
    assert np.degrees(np.arccos(np.clip((np.trace(relative) - 1) / 2, -1, 1))) < 3.0


def test_fast_reset_gives_the_hard_resets_absolute_control_episode(runs):
    fast, hard = runs["fast"], runs["hard"]
    np.testing.assert_array_equal(fast["pos0"], hard["pos0"])
    np.testing.assert_array_equal(fast["mat0"], hard["mat0"])
    np.testing.assert_array_equal(fast["agentview"], hard["agentview"])
    assert len(fast["states"]) == len(hard["states"]) == EPISODE_STEPS
    for a, b in zip(fast["states"], hard["states"]):
        np.testing.assert_array_equal(a, b)
    for name in fast["last"]:
        np.testing.assert_array_equal(fast["last"][name], hard["last"][name])
    assert np.linalg.norm(fast["last"]["robot0_eef_pos"] - fast["pos0"]) > 0.02  # the targets moved the arm
