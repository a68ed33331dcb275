"""Shared test set-up: headless EGL before anything imports MuJoCo or robosuite; the Hugging
Face hub offline (read when huggingface_hub is imported), so no test waits on the network; how
the files are spread over pytest-xdist workers (``make test``)."""

import os
from pathlib import Path

import pytest

os.environ["HF_HUB_OFFLINE"] = "1"
if os.environ.get("PYTEST_XDIST_WORKER"):
    # One of several parallel workers: one math thread each (read when torch is imported) and one Mesa
    # llvmpipe rendering thread for each of its simulator workers (which inherit the variable), so that
    # the workers share the cores instead of each spinning threads on all of them. llvmpipe's frames do
    # not depend on its thread count (OpenVLA-OFT's and FLOWER's cameras compared bit for bit at 1, 2, 3).
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("LP_NUM_THREADS", "1")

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
    ``<root>/smolvla``, ``<root>/pi05`` and ``<root>/xvla``.

    Written once per test session: the pytest-xdist workers of one session share the folder (the first
    to arrive writes it under a lock; the others wait and read it)."""
    from filelock import FileLock

    from libero_ivra.policies import flower, oft, openvla, pi05, smolvla, xvla

    shared = tmp_path_factory.getbasetemp().parent if os.environ.get("PYTEST_XDIST_WORKER") else \
        tmp_path_factory.getbasetemp()
    root, done = shared / "tiny", shared / "tiny.done"
    with FileLock(str(shared / "tiny.lock")):
        if not done.exists():
            openvla.make_tiny_checkpoint(root / "openvla", seed=0)
            flower.make_tiny_checkpoint(root / "flower", seed=0)
            oft.make_tiny_checkpoint(root / "oft", seed=0)
            smolvla.make_tiny_checkpoint(root / "smolvla", seed=0)
            pi05.make_tiny_checkpoint(root / "pi05", seed=0)
            xvla.make_tiny_checkpoint(root / "xvla", seed=0)
            done.touch()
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


#: Test files that share one pytest-xdist worker: the Ray files start clusters on this machine, and they
#: and the worker files compare runs with the session's ``quick_random_reference`` (made once per worker).
SHARED_WORKER = {"test_ray": "quick-random", "test_ray_driver": "quick-random", "test_workers": "quick-random",
                 "test_warm_pools": "quick-random"}
#: The files whose tests take longest, started first so that no long file is left for the end of a
#: parallel run (measured with --durations; the order of the other files stays as collected). ``make test``
#: passes ``--no-loadscope-reorder``: xdist would otherwise order the files by their number of tests.
LONGEST_FIRST = ("test_ray", "test_faults", "test_liberoplus", "test_render_on_demand", "test_workers",
                 "test_models_e2e", "test_smolvla_sim", "test_layouts", "test_sim_real", "test_resets",
                 "test_serving_run", "test_simulator", "test_new_user", "test_reliability", "test_checkpoint_first")


def pytest_collection_modifyitems(config, items):
    """``make test`` runs pytest-xdist with ``--dist loadgroup``: each file's tests run on one worker (so
    a module-scoped simulator or model fixture is built once), the Ray files on the same one."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(SHARED_WORKER.get(item.path.stem, item.path.stem)))
    rank = {stem: i for i, stem in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.stem, len(rank)))  # stable: each file keeps its order
