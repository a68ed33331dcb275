"""The fast reset (``libero_ivra/sim/resets.py``) against LIBERO's hard reset, bit for bit.

Two scenes carry every piece the fast reset restores (``CASES``). On LIBERO-Long task 8 trials
2, 0, 1 run in one env: trial 2 replays two resets from the stream's start, trials 0 and 1 start
from states already reached, each after another trial's episode. What is compared is in
``reset_equivalence.py``; ``benchmarks/check_resets.py`` checks more tasks of every suite.
"""

from __future__ import annotations

from dataclasses import replace

import pytest
from reset_equivalence import PIECES, mismatches, ours, reference

from libero_ivra.presets import load_policy_preset

# OpenVLA's protocol (robosuite 1.4.1 emulated, the seeded reference loop) with both cameras, small.
PROTOCOL = replace(load_policy_preset("openvla").protocol, cameras=("agentview", "robot0_eye_in_hand"), image_size=96)
#: (benchmark, task, trials in our order, pieces left out afterwards). LIBERO-Long task 8 ("turn on
#: the stove and put the moka pot on it") has fixtures placed per reset, a turn-on sampler, the
#: stove burner whose site alpha LIBERO toggles, and the gripper; on LIBERO-PRO's libero_object_object
#: task 4 the constraint solver stops short of convergence, so its warm start shows.
CASES = [
    ("libero_10", 8, [2, 0, 1], ("body_poses", "site_rgba", "property_samplers", "gripper_action")),
    ("libero_object_object", 4, [0], ("forward_passes",)),
]


def test_the_cases_leave_out_every_piece():
    assert sorted(p for *_, pieces in CASES for p in pieces) == sorted(PIECES)


@pytest.mark.parametrize("benchmark, task, order, pieces", CASES, ids=[f"{b}-{t}" for b, t, *_ in CASES])
def test_fast_reset_is_the_hard_reset_and_needs_every_piece(benchmark, task, order, pieces):
    """The trials bit-identical to the reference loop's hard resets; then, in the same env, each
    piece left out of one trial makes that trial differ (``reset_equivalence.ours`` says why one
    env suffices)."""
    hard = reference(benchmark, task, PROTOCOL, max(order) + 1)
    exact = [(k, None) for k in order]
    left_out = [(order[i % len(order)], piece) for i, piece in enumerate(pieces)]
    found = mismatches(hard, exact + left_out, ours(benchmark, task, PROTOCOL, exact + left_out))
    assert [label for label in found if "without" not in label] == [], found
    assert [piece for piece in pieces if not any(f"without {piece} " in label for label in found)] == [], found
