"""The fast reset (``libero_ivra/sim/resets.py``) against LIBERO's hard reset, bit for bit.

One scene carries every piece the fast reset restores: LIBERO-Long task 8 ("turn on the stove
and put the moka pot on it"): fixtures placed per reset, a turn-on sampler (the growing sampler
list), the stove burner whose site alpha LIBERO toggles, and the gripper. Trials 2, 0, 1 run in
one env: trial 2 replays two resets from the stream's start, trials 0 and 1 start from states
already reached, each after another trial's episode. What is compared is in
``reset_equivalence.py``; ``benchmarks/check_resets.py`` checks every task of every suite.
"""

from __future__ import annotations

from dataclasses import replace

import pytest
from reset_equivalence import PIECES, mismatches, ours, reference

from libero_ivra.presets import load_policy_preset

BENCHMARK, TASK = "libero_10", 8
# OpenVLA's protocol (robosuite 1.4.1 emulated, the seeded reference loop) with both cameras, small.
PROTOCOL = replace(load_policy_preset("openvla").protocol, cameras=("agentview", "robot0_eye_in_hand"), image_size=96)
ORDER = [2, 0, 1]


@pytest.fixture(scope="module")
def hard():
    """The reference loop: one fresh env, LIBERO's hard reset before each of trials 0, 1, 2."""
    return reference(BENCHMARK, TASK, PROTOCOL, len(ORDER))


def test_fast_reset_is_the_hard_reset_and_needs_every_piece(hard):
    """Trials 2, 0, 1 bit-identical to the hard reset; then, in the same env, each restored piece
    left out of one trial makes that trial differ (``reset_equivalence.ours`` says why one env suffices)."""
    exact = [(k, None) for k in ORDER]
    left_out = [(ORDER[i % len(ORDER)], piece) for i, piece in enumerate(PIECES)]
    found = mismatches(hard, exact + left_out, ours(BENCHMARK, TASK, PROTOCOL, exact + left_out))
    assert [label for label in found if "without" not in label] == [], found
    assert [piece for piece in PIECES if not any(f"without {piece} " in label for label in found)] == [], found
