"""Shared test set-up: headless EGL before anything imports MuJoCo or robosuite; the Hugging
Face hub offline (read when huggingface_hub is imported), so no test waits on the network."""

import os
from pathlib import Path

import pytest

os.environ["HF_HUB_OFFLINE"] = "1"

from libero_ivra.sim.rendering import configure_headless

configure_headless()


@pytest.fixture(scope="module")
def torch_one_thread():
    """Small CPU models run fastest on one thread (and do not thrash a shared machine)."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session")
def tiny_checkpoints(tmp_path_factory):
    """Tiny random checkpoints (seed 0) of every model kind, in ``<root>/openvla``, ``<root>/flower``, ``<root>/oft``,
    ``<root>/smolvla`` and ``<root>/pi05``."""
    from libero_ivra.policies import flower, oft, openvla, pi05, smolvla

    root = tmp_path_factory.mktemp("tiny")
    openvla.make_tiny_checkpoint(root / "openvla", seed=0)
    flower.make_tiny_checkpoint(root / "flower", seed=0)
    oft.make_tiny_checkpoint(root / "oft", seed=0)
    smolvla.make_tiny_checkpoint(root / "smolvla", seed=0)
    pi05.make_tiny_checkpoint(root / "pi05", seed=0)
    return root


QUICK_RANDOM = Path(__file__).parent / "fixtures" / "quick-random.toml"  # 96 px, 2 settle steps


@pytest.fixture(scope="session")
def quick_random_spec():
    """The quick random preset on LIBERO-Goal task 0: 3 trials of 6 steps."""
    from libero_ivra.spec import build_spec

    return build_spec(suite="goal", model=str(QUICK_RANDOM), tasks=(0,), trials=3, max_steps=6)


@pytest.fixture(scope="session")
def quick_random_reference(quick_random_spec, tmp_path_factory):
    """The records of ``quick_random_spec`` run locally, one worker, batch 1: what every layout and backend must give."""
    from planted_stores import episode_records

    from libero_ivra.options import ExecutionOptions
    from libero_ivra.run.runner import execute

    out = tmp_path_factory.mktemp("reference")
    run, _ = execute(quick_random_spec, out, ExecutionOptions(workers=1, batch_size=1))
    return episode_records(out, run)
