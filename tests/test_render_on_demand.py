"""Render on demand: frames are rendered only where read, and episodes are the same as when every step renders."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from libero_ivra.options import ExecutionOptions
from libero_ivra.policies.base import ChunkingPolicy
from libero_ivra.presets import load_policy_preset
from libero_ivra.run.pool import StartResult, StepResult
from libero_ivra.run.runner import STORE_NAME, execute
from libero_ivra.run.scheduler import evaluate
from libero_ivra.sim.libero_env import LiberoTaskEnv
from libero_ivra.spec import EpisodeKey, build_spec
from libero_ivra.store import Store

QUICK_RANDOM = Path(__file__).parent / "fixtures" / "quick-random.toml"
FRAME = {"agentview": np.zeros((2, 2, 3), np.uint8)}


class FixedChunks(ChunkingPolicy):
    """Chunks of ``chunk`` fixed actions; records the frames each model call was given."""

    def __init__(self, chunk: int) -> None:
        super().__init__()
        self.chunk = chunk
        self.seen: list[object] = []

    def predict_chunks(self, slots, frames, instructions):
        self.seen += frames
        return np.zeros((len(slots), self.chunk, 7))


class ObservingPool:
    """One slot; records which starts and steps were asked to render, and renders just those."""

    n_slots = 1

    def __init__(self) -> None:
        self.observed: list[bool] = []

    def start(self, assignments, observe):
        self.observed.append(0 in observe)
        return {0: StartResult(FRAME if 0 in observe else None, "task", "h")}

    def step(self, actions, observe):
        self.observed.append(0 in observe)
        return {0: StepResult(FRAME if 0 in observe else None, False)}


class FilmAll:
    """A video recorder that films every episode and keeps its frames in a list."""

    def __init__(self) -> None:
        self.frames: list[object] = []

    def wants(self, key):
        return True

    def open(self, key, instruction):
        recorder = self

        class Clip:
            def add(self, frames):
                recorder.frames.append(frames)

            def save(self, success, error):
                return None

        return Clip()


def test_only_replanning_steps_are_rendered():
    pool, policy, done = ObservingPool(), FixedChunks(chunk=3), []
    evaluate(pool, policy, [EpisodeKey("libero_goal", 0, 0)], max_steps=7, base_seed=7, on_episode=done.append)
    # start: read by the first call; after steps 1..7 the policy replans before steps 4 and 7; the
    # frames after the last step are never read.
    assert pool.observed == [True, False, False, True, False, False, True, False]
    assert done[0].steps == 7 and len(policy.seen) == 3 and all(f is FRAME for f in policy.seen)


def test_filmed_episode_renders_every_step():
    pool, recorder, done = ObservingPool(), FilmAll(), []
    evaluate(pool, FixedChunks(chunk=3), [EpisodeKey("libero_goal", 0, 0)], max_steps=5, base_seed=7,
             on_episode=done.append, recorder=recorder)
    assert pool.observed == [True] * 6 and len(recorder.frames) == 6


def test_unrendered_steps_leave_physics_and_later_frames_unchanged():
    """Same actions with every step rendered and with only a few: same states, done flags and frames.

    On OpenVLA-OFT's protocol (two rotated cameras and robot state): what a rendered step hands the
    policy is robosuite's own observation of that step, images rotated 180 degrees, state as is.
    """
    protocol = replace(load_policy_preset("oft").protocol, image_size=64, wait_steps=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (12, 7))
    rendered = {3, 10, 11}
    env = LiberoTaskEnv("libero_goal", 0, protocol)
    robosuite_step, raw = env._env.step, []

    def recording_step(action):
        result = robosuite_step(action)
        raw.append(result[0])  # the observation dict robosuite returned for this step
        return result

    env._env.step = recording_step
    try:
        runs = []
        for every in (True, False):
            renders = env._cameras.renders
            first = env.start(0)
            states, frames, dones = [env._env.env.sim.get_state().flatten()], {0: first}, []
            for i, action in enumerate(actions, start=1):
                obs, done = env.step(action, render=every or i in rendered)
                states.append(env._env.env.sim.get_state().flatten())
                dones.append(done)
                if obs is not None:
                    frames[i] = obs
                    for cam in protocol.cameras:
                        np.testing.assert_array_equal(obs[cam], raw[-1][f"{cam}_image"][::-1, ::-1])
                    for name in protocol.state:
                        np.testing.assert_array_equal(obs[name], raw[-1][name])
            runs.append((np.stack(states), frames, dones, env._cameras.renders - renders))
    finally:
        env.close()
    (states_a, frames_a, dones_a, renders_a), (states_b, frames_b, dones_b, renders_b) = runs
    np.testing.assert_array_equal(states_a, states_b)
    assert dones_a == dones_b
    assert sorted(frames_b) == [0, *sorted(rendered)]
    for i, frames in frames_b.items():
        assert sorted(frames) == sorted([*protocol.cameras, *protocol.state])
        for name in frames:
            np.testing.assert_array_equal(frames[name], frames_a[i][name])
    assert (renders_a, renders_b) == (2 * (1 + len(actions)), 2 * (1 + len(rendered)))  # first frame + steps, 2 cameras


def stored(out: Path, run: str) -> dict[EpisodeKey, tuple]:
    with Store.open(out / STORE_NAME) as store:
        return {r.key: (r.success, r.steps, r.action_digest, r.first_frame_hash, r.error) for r in store.episodes(run)}


# FLOWER: 12 steps cross its 10-action chunk boundary (replans before steps 1 and 11), two slots
# in one batch. Each case compares runs of one layout: a tiny FLOWER's batched forward is not
# bit-identical between batch 1 and batch 2 on CPU.
# Workers 1 and 2 across the kinds: OpenVLA on one worker, random and FLOWER (chunk boundary crossed) on two.
# OpenVLA-OFT (both cameras and the robot state read only when it replans) is test_models_e2e.py's.
@pytest.mark.parametrize("model, workers, max_steps", [
    ("random", 2, 6), ("openvla", 1, 3), ("flower", 2, 12),
])
def test_episodes_are_the_same_as_when_every_step_renders(model, workers, max_steps, tiny_checkpoints, tmp_path,
                                                          torch_one_thread):
    preset, checkpoint = (str(QUICK_RANDOM), None) if model == "random" else (model, str(tiny_checkpoints / model))
    spec = build_spec(suite="goal", model=preset, tasks=(0,), trials=workers, max_steps=max_steps,
                      checkpoint=checkpoint)
    results = []
    for every in (True, False):
        out = tmp_path / f"every-{every}"
        run, _ = execute(spec, out, ExecutionOptions(device="cpu", workers=workers, render_every_step=every))
        results.append(stored(out, run))
    reference, on_demand = results
    assert len(reference) == workers
    assert all(error is None and steps == max_steps for _, steps, _, _, error in reference.values())
    assert on_demand == reference
