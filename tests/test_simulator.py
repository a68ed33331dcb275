"""Each protocol's simulator: robosuite 1.4.1 (OpenVLA) emulated on the installed 1.4.0, checked
against golden data recorded once on a real robosuite 1.4.1 (tests/fixtures/robosuite141/)."""

import json
from pathlib import Path

import numpy as np
import pytest

from libero_ivra.sim.simulator import simulator_fingerprint, simulator_models
from simulator_golden import record

GOLDEN = json.loads((Path(__file__).parent / "fixtures" / "robosuite141" / "golden.json").read_text())

#: float64 physics is not bit-reproducible across CPUs: on an AMD EPYC (AVX2) the emulated trajectory
#: is 9.5e-15 off the golden one after 30 steps (67 of 164 values differ). Installed 1.4.0 (no
#: link7 collision geom) is 3.6e-3 off at step 20 and 0.35 at step 30. The tolerance sits 1e4 above
#: the first and 3e7 below the second.
TRAJECTORY_TOL = 1e-10


def trajectory_distance(trajectory: dict) -> float:
    """Largest qpos difference from the golden trajectory, over both episodes and every recorded step."""
    assert trajectory.keys() == GOLDEN["trajectory"].keys()
    return max(float(np.abs(np.array(trajectory[k]) - np.array(GOLDEN["trajectory"][k])).max()) for k in trajectory)


def _record(simulator, steps=True):
    from libero.libero.envs import OffScreenRenderEnv

    return record(OffScreenRenderEnv, lambda: simulator_models(simulator), steps)


@pytest.fixture(scope="module")
def emulated():
    return _record("robosuite-1.4.1")


@pytest.mark.parametrize("field", sorted(GOLDEN["model"]))
def test_emulated_141_compiles_the_141_scene(emulated, field):
    assert emulated["model"][field] == GOLDEN["model"][field]


def test_emulated_141_steps_like_141(emulated):
    assert trajectory_distance(emulated["trajectory"]) <= TRAJECTORY_TOL


def test_installed_140_is_the_other_simulator():
    plain = _record("robosuite-1.4.0")
    assert trajectory_distance(plain["trajectory"]) > 1e6 * TRAJECTORY_TOL
    assert plain["model"]["counts"]["ngeom"] == GOLDEN["model"]["counts"]["ngeom"] - 1
    assert "robot0_link7_collision" not in plain["model"]["geom_names"]
    assert "robot0_link7_collision" in GOLDEN["model"]["geom_names"]


def test_fingerprint_says_how_the_simulator_was_provided():
    assert simulator_fingerprint("robosuite-1.4.0") == {"simulator": "robosuite-1.4.0", "provided": "installed"}
    assert simulator_fingerprint("robosuite-1.4.1")["provided"].startswith("emulated on robosuite-1.4.0")
