"""Statistics against hand-computed and published values."""

import pytest

from libero_ivra.stats import (
    PairedTable,
    mcnemar_exact,
    mcnemar_exact_greater,
    paired_difference_interval,
    wilson_interval,
)


def test_wilson_45_of_50():
    low, high = wilson_interval(45, 50)
    assert round(100 * low, 1) == 78.6
    assert round(100 * high, 1) == 95.7


@pytest.mark.parametrize("s, n, low, high", [(25, 50, 36.6, 63.4), (48, 50, 86.5, 98.9), (50, 50, 92.9, 100.0),
                                             (475, 500, 92.7, 96.6)])
def test_wilson_reference_values(s, n, low, high):
    lo, hi = wilson_interval(s, n)
    assert (round(100 * lo, 1), round(100 * hi, 1)) == (low, high)


def test_wilson_empty_is_uninformative():
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_mcnemar_10_vs_2():
    # 2 * (C(12,0) + C(12,1) + C(12,2)) / 2^12 = 158 / 4096
    assert round(mcnemar_exact(10, 2), 4) == 0.0386
    assert mcnemar_exact(2, 10) == mcnemar_exact(10, 2)


def test_mcnemar_edge_cases():
    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(5, 5) == 1.0
    assert mcnemar_exact(6, 0) == pytest.approx(2 / 64)


def test_one_sided_mcnemar():
    # P[Binom(12, 1/2) >= 10] = 79 / 4096: half the two-sided value
    assert mcnemar_exact_greater(10, 2) == pytest.approx(79 / 4096)
    assert mcnemar_exact_greater(2, 10) == pytest.approx(1 - (1 + 12) / 4096)
    assert mcnemar_exact_greater(0, 0) == 1.0
    assert mcnemar_exact_greater(0, 7) == 1.0


def test_paired_table_counts_and_delta():
    t = PairedTable.from_outcomes([(True, True), (True, False), (False, True), (False, True), (False, False)])
    assert (t.both, t.a_only, t.b_only, t.neither) == (1, 1, 2, 1)
    assert (t.n, t.successes_a, t.successes_b) == (5, 2, 3)
    assert t.delta == pytest.approx(0.2)
    assert (t + t).n == 10


def test_newcombe_paired_interval_reference():
    # Fagerland, Lydersen & Laake, "Statistical Analysis of Contingency Tables", chapter 8
    # (Cavo et al. 2012): table [[59, 6], [16, 80]], difference -0.0621 (95% CI -0.1186 to -0.0046)
    # for rate_1 - rate_2; here A is the first margin, so rate_B - rate_A has the opposite sign.
    t = PairedTable(both=59, a_only=6, b_only=16, neither=80)
    low, high = paired_difference_interval(t)
    assert round(t.delta, 4) == 0.0621
    assert (round(low, 4), round(high, 4)) == (0.0046, 0.1186)


def test_newcombe_interval_bounds():
    assert paired_difference_interval(PairedTable(0, 0, 0, 0)) == (-1.0, 1.0)
    low, high = paired_difference_interval(PairedTable(0, 0, 10, 0))
    assert high == 1.0 and 0.6 < low < 1.0
    low, high = paired_difference_interval(PairedTable(20, 0, 0, 0))
    assert low < 0 < high
