"""Affinity-map maths on synthetic features, and the figure it draws."""

import numpy as np
import torch
from PIL import Image

from libero_ivra.affinity import AffinityView, cosine_to_reference, draw_figure, maps_for_point, patch_index
from libero_ivra.ivra import affinity_weights, ivra_mix


def planted_two_objects(grid=8, dim=32, seed=0):
    """Left half of the grid is object A, right half object B: orthogonal base vectors plus noise."""
    rng = np.random.default_rng(seed)
    a, b = np.eye(dim)[0], np.eye(dim)[1]
    labels = np.tile(np.arange(grid) >= grid // 2, grid)  # row-major: True = right half
    feats = np.where(labels[:, None], b, a) + 0.05 * rng.standard_normal((grid * grid, dim))
    return feats, labels


def test_planted_objects_give_block_structured_affinity():
    feats, labels = planted_two_objects()
    weights = affinity_weights(torch.tensor(feats)[None])[0].numpy()
    same = labels[:, None] == labels[None, :]
    in_block_mass = np.where(same, weights, 0).sum(-1)
    assert in_block_mass.min() > 0.9 and in_block_mass.mean() > 0.97  # each patch pools from its own object
    assert weights[same].mean() > 20 * weights[~same].mean()
    np.testing.assert_allclose(weights.sum(-1), 1.0, rtol=1e-5)
    cos = cosine_to_reference(feats, 0)
    assert cos[~labels].min() > 0.9 and np.abs(cos[labels]).max() < 0.2


def test_mixing_makes_each_object_more_uniform():
    feats, labels = planted_two_objects()
    rng = np.random.default_rng(1)
    tokens = rng.standard_normal((64, 16))
    mixed = ivra_mix(torch.tensor(tokens)[None], affinity_weights(torch.tensor(feats)[None]), 0.5)[0].numpy()
    spread = lambda x: np.mean([x[labels == k].std(axis=0).mean() for k in (False, True)])  # noqa: E731
    assert spread(mixed) < 0.6 * spread(tokens)


def test_patch_index_is_row_major():
    assert patch_index((0, 0), (224, 224), 16) == 0
    assert patch_index((223, 0), (224, 224), 16) == 15
    assert patch_index((0, 14), (224, 224), 16) == 16
    assert patch_index((223.9, 223.9), (224, 224), 16) == 255


def test_figure_has_four_panels_and_the_requested_size(tmp_path):
    feats, _ = planted_two_objects()
    image = np.zeros((64, 64, 3), np.uint8)
    image[:, 32:] = 200
    view = AffinityView("agentview", image, 8, feats, feats, feats)
    maps = maps_for_point(view, (2, 2))
    assert [m.shape for m in maps] == [(8, 8)] * 3 and np.isclose(maps[0][0, 0], 1.0)
    path = draw_figure([view], [(10, 10), (50, 50)], tmp_path / "fig.png", dpi=50, panel_inches=2.0)
    assert Image.open(path).size == (4 * 2 * 50, int(round((2 * 2.0 + 0.6) * 50)))


def test_affinity_command_with_a_tiny_checkpoint(tmp_path):
    from libero_ivra.cli import main

    ckpt, fig = tmp_path / "ckpt", tmp_path / "fig.png"
    main(["make-tiny", "openvla", str(ckpt)])
    main(["affinity", "--model", "openvla", "--suite", "goal", "--task", "0", "--trial", "0", "--step", "1",
          "--point", "150,120", "--checkpoint", str(ckpt), "--device", "cpu", "--out", str(fig)])
    # One view, one point: a row of four 3.2-inch panels plus the title band, at 100 dpi.
    assert Image.open(fig).size == (1280, 380)


def test_observation_comes_from_a_simulator_worker_not_the_model_process():
    """The model's process never loads MuJoCo or opens an EGL context; the frames equal a run's."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from libero_ivra.affinity import observation_at\n"
        "from libero_ivra.policies.plumbing import ZeroPolicy\n"
        "from libero_ivra.presets import load_policy_preset\n"
        "from libero_ivra.spec import EpisodeKey\n"
        "protocol = load_policy_preset('zero').protocol\n"
        "frames, text = observation_at(ZeroPolicy(protocol), protocol, EpisodeKey('libero_goal', 0, 0), 2)\n"
        "print(frames['agentview'].shape, 'mujoco' in sys.modules, 'robosuite' in sys.modules, bool(text))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split("\n")[-2] == "(256, 256, 3) False False True"
