"""Shared test set-up: headless EGL before anything imports MuJoCo or robosuite; the Hugging
Face hub offline (read when huggingface_hub is imported), so no test waits on the network."""

import os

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
    """Tiny random checkpoints (seed 0) of every model kind, in ``<root>/openvla``, ``<root>/flower`` and ``<root>/oft``."""
    from libero_ivra.policies import flower, oft, openvla

    root = tmp_path_factory.mktemp("tiny")
    openvla.make_tiny_checkpoint(root / "openvla", seed=0)
    flower.make_tiny_checkpoint(root / "flower", seed=0)
    oft.make_tiny_checkpoint(root / "oft", seed=0)
    return root
