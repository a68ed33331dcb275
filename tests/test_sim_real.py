"""Real LIBERO tasks with real EGL rendering, through the whole loop."""

from dataclasses import replace

import numpy as np
import pytest

from libero_ivra.policies.base import Policy
from libero_ivra.presets import load_policy_preset
from libero_ivra.run.runner import execute
from libero_ivra.run.scheduler import evaluate
from libero_ivra.run.workers import ProcessPool
from libero_ivra.sim.libero_env import LiberoTaskEnv
from libero_ivra.spec import EpisodeKey, build_spec
from libero_ivra.store import STORE_NAME, Store


class RecordingPolicy(Policy):
    """Keeps every frame it is shown and answers with the zero-motion action."""

    def __init__(self, protocol):
        self.cameras, self.image_size = protocol.cameras, protocol.image_size
        self.frames, self.instructions, self.resets = [], [], []

    def reset(self, slot, seed):
        self.resets.append((slot, seed))

    def act(self, slots, frames, instructions):
        self.frames.extend(frames)
        self.instructions.extend(instructions)
        return np.zeros((len(slots), 7))


@pytest.mark.parametrize(
    "suite, preset, shape_by_camera",
    [
        # OpenVLA-OFT: both cameras at 256 and the robot state it reads (float64, robosuite's shapes).
        ("libero_goal", "oft", {"agentview": (256, 256, 3), "robot0_eye_in_hand": (256, 256, 3),
                                "robot0_eef_pos": (3,), "robot0_eef_quat": (4,), "robot0_gripper_qpos": (2,)}),
        ("libero_spatial", "flower", {"agentview": (224, 224, 3), "robot0_eye_in_hand": (224, 224, 3)}),
    ],
)
def test_policy_sees_requested_cameras_at_requested_size(suite, preset, shape_by_camera):
    protocol = load_policy_preset(preset).protocol
    policy = RecordingPolicy(protocol)
    pool = ProcessPool(protocol, n_slots=1)  # frames reach the policy through shared memory
    records = []
    key = EpisodeKey(suite, 0, 0)
    try:
        evaluate(pool, policy, [key], max_steps=3, base_seed=7, on_episode=records.append)
    finally:
        pool.close()
    (rec,) = records
    assert (rec.success, rec.steps, rec.error) == (False, 3, None)
    assert rec.seed == key.seed() and policy.resets == [(0, key.seed())]
    assert len(policy.frames) == 3 and len(rec.first_frame_hash) == 16
    for frames in policy.frames:
        assert {cam: img.shape for cam, img in frames.items()} == shape_by_camera
        assert all(frames[cam].dtype == np.uint8 for cam in protocol.cameras)
        assert all(frames[name].dtype == np.float64 for name in protocol.state)
    assert policy.instructions[0] and len(set(policy.instructions)) == 1


@pytest.mark.parametrize(
    "benchmark, instruction",
    [("libero_goal_lan", "open the cabinet’s middle drawer"),  # the perturbed text from the BDDL
     ("libero_goal_swap", "open the middle drawer of the cabinet")],
)
def test_libero_pro_variants_run(benchmark, instruction):
    protocol = load_policy_preset("openvla").protocol
    policy = RecordingPolicy(protocol)
    pool = ProcessPool(replace(protocol, wait_steps=1), n_slots=1)
    records = []
    try:
        evaluate(pool, policy, [EpisodeKey(benchmark, 0, 0)], max_steps=2, base_seed=7, on_episode=records.append)
    finally:
        pool.close()
    assert [(r.steps, r.error) for r in records] == [(2, None)]
    assert policy.instructions == [instruction, instruction]


def test_rotation_follows_the_preset():
    rotated = load_policy_preset("openvla").protocol
    raw = replace(rotated, rotate_180=False, wait_steps=0)
    frames = {}
    for name, protocol in (("rotated", rotated), ("raw", raw)):
        env = LiberoTaskEnv("libero_goal", 1, protocol)
        try:
            frames[name] = env.start(0)["agentview"]
        finally:
            env.close()
    np.testing.assert_array_equal(frames["rotated"], frames["raw"][::-1, ::-1])
    assert not np.array_equal(frames["rotated"], frames["raw"])


def test_zero_policy_run_is_stored_and_resumes(tmp_path):
    spec = build_spec(suite="goal", model="zero", tasks=(0,), trials=2, max_steps=4)
    run, plan = execute(spec, tmp_path)
    assert len(plan.todo) == 2
    with Store.open(tmp_path / STORE_NAME) as store:
        rows = store.episodes(run)
        meta = store.get_run(run)
        actions = store.episode_actions(run, rows[0].key)
    assert [(r.trial, r.success, r.steps, r.error) for r in rows] == [(0, False, 4, None), (1, False, 4, None)]
    assert len({r.first_frame_hash for r in rows}) == 2  # different initial states render differently
    np.testing.assert_array_equal(actions, np.tile([0, 0, 0, 0, 0, 0, -1.0], (4, 1)))
    assert meta.fingerprint["versions"]["mujoco"] == "3.3.2"
    assert meta.spec["policy"]["model"] == "zero" and meta.ended_at is not None

    again, plan = execute(spec, tmp_path)
    assert again == run and plan.todo == []
