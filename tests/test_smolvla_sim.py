"""LeRobot's LIBERO protocol in the real simulator, with the tiny SmolVLA.

- Layouts, frames and state: trial k's start equals LIBERO's own env driven as ``lerobot-eval``
  drives env k of its vector env (built, reset once, ``seed(1000 + k)``, reset, ``set_init_state``),
  its frames turned as ``LiberoProcessorStep`` turns them, its state the observation's.
- A chunk runs open loop: frames reach the policy only on replanning steps.
- Records are identical with one and two workers and with ``--render-every-step``.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from libero_ivra.options import ExecutionOptions
from libero_ivra.policies import build_policy
from libero_ivra.presets import load_policy_preset
from libero_ivra.run.runner import execute
from libero_ivra.run.scheduler import evaluate
from libero_ivra.run.workers import ProcessPool
from libero_ivra.sim.libero_env import LiberoTaskEnv
from libero_ivra.sim.simulator import simulator_models
from libero_ivra.spec import EpisodeKey, build_spec
from libero_ivra.store import STORE_NAME, Store

TRIAL = 1


def test_trial_start_is_lerobot_evals_env_k():
    from libero.libero import get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    protocol = load_policy_preset("smolvla").protocol
    ours = LiberoTaskEnv("libero_goal", 0, protocol)
    try:
        frames = ours.start(TRIAL)
        state = ours._env.env.sim.get_state().flatten()
        body_pos = ours._env.env.sim.model.body_pos.copy()
        settled = [ours.step(np.asarray(protocol.wait_action))[0] for _ in range(2)]
    finally:
        ours.close()
    from libero_ivra.sim.libero_env import _benchmark

    suite = _benchmark("libero_goal")
    task = suite.get_task(0)
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    with simulator_models(protocol.simulator):
        ref = OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=256, camera_widths=256)
        try:
            ref.reset()  # LiberoEnv._make_envs_task
            ref.seed(protocol.env_seed + TRIAL)  # LiberoEnv.reset(seed): _env.seed(seed), _env.reset()
            ref.reset()
            raw = ref.set_init_state(suite.get_task_init_states(0)[TRIAL])
            ref_state = ref.env.sim.get_state().flatten()
            ref_body_pos = ref.env.sim.model.body_pos.copy()
            ref_settled = [ref.step(list(protocol.wait_action))[0] for _ in range(2)]
        finally:
            ref.close()
    np.testing.assert_array_equal(body_pos, ref_body_pos)  # the fixture layout of trial k
    np.testing.assert_array_equal(state, ref_state)
    for got, want in [(frames, raw), *zip(settled, ref_settled)]:
        for cam in ("agentview", "robot0_eye_in_hand"):
            np.testing.assert_array_equal(got[cam], want[f"{cam}_image"][::-1, ::-1])  # torch.flip(dims=[2, 3])
        for name in protocol.state:
            np.testing.assert_array_equal(got[name], want[name])


class Recording:
    """Wraps a policy; records whether each act call was handed frames."""

    def __init__(self, policy):
        self.policy = policy
        self.cameras, self.image_size, self.state_keys = policy.cameras, policy.image_size, policy.state_keys
        self.handed: list[bool] = []

    def reset(self, slot, seed):
        self.policy.reset(slot, seed)

    def observes_next(self, slot):
        return self.policy.observes_next(slot)

    def act(self, slots, frames, instructions):
        self.handed += [f is not None for f in frames]
        return self.policy.act(slots, frames, instructions)

    def close(self):
        self.policy.close()


def test_a_chunk_runs_open_loop_and_frames_are_read_only_when_replanning(tiny_checkpoints, torch_one_thread):
    spec = build_spec(suite="goal", model="smolvla", tasks=(0,), trials=1, max_steps=11,
                      checkpoint=str(tiny_checkpoints / "smolvla"))
    policy = Recording(build_policy(spec, ExecutionOptions(device="cpu")))
    pool = ProcessPool(spec.preset.protocol, n_slots=1)
    records = []
    try:
        evaluate(pool, policy, spec.episode_keys(), max_steps=11, base_seed=spec.seed, on_episode=records.append)
    finally:
        pool.close()
        policy.close()
    (rec,) = records
    assert (rec.error, rec.steps) == (None, 11)
    assert policy.handed == [True] + [False] * 9 + [True]  # n_action_steps = 10 in the tiny checkpoint


def stored(out, run):
    with Store.open(out / STORE_NAME) as store:
        return {r.key: (r.success, r.steps, r.action_digest, r.first_frame_hash, r.error) for r in store.episodes(run)}


def test_records_are_identical_for_workers_and_render_every_step(tiny_checkpoints, tmp_path, torch_one_thread):
    spec = build_spec(suite="goal", model="smolvla", tasks=(0,), trials=2, max_steps=11,
                      checkpoint=str(tiny_checkpoints / "smolvla"))
    results = []
    for workers, every in ((1, False), (2, False), (2, True)):
        out = tmp_path / f"w{workers}-{every}"
        run, _ = execute(spec, out, ExecutionOptions(device="cpu", workers=workers, render_every_step=every))
        results.append(stored(out, run))
    assert len(results[0]) == 2
    assert all(error is None and steps == 11 for _, steps, _, _, error in results[0].values())
    assert results[1] == results[0] and results[2] == results[0]
