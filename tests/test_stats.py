"""Statistics against hand-computed and published values."""

import math

import pytest

from libero_ivra.errors import UserError
from libero_ivra.stats import (
    PairedTable,
    mcnemar_exact,
    mcnemar_exact_greater,
    mcnemar_power,
    mcnemar_sample_size,
    min_detectable_difference,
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


# Planning: the exact McNemar power against an independent computation.

def _enumerated_power(n: int, p11: float, p10: float, p01: float, alpha: float, two_sided: bool = True) -> float:
    """Sum of the multinomial probabilities of every paired table (n11, n10, n01, n00) the test rejects."""
    p00 = 1 - p11 - p10 - p01
    total = 0.0
    for n10 in range(n + 1):
        for n01 in range(n + 1 - n10):
            p = mcnemar_exact(n10, n01) if two_sided else mcnemar_exact_greater(n01, n10)
            if p > alpha:
                continue
            rest = n - n10 - n01
            for n11 in range(rest + 1):
                ways = math.comb(n, n10) * math.comb(n - n10, n01) * math.comb(rest, n11)
                total += ways * p11**n11 * p10**n10 * p01**n01 * p00 ** (rest - n11)
    return total


@pytest.mark.parametrize("n, p11, p10, p01", [(12, 0.5, 0.1, 0.3), (20, 0.6, 0.05, 0.2), (25, 0.3, 0.2, 0.25),
                                              (18, 0.0, 0.0, 0.4)])
@pytest.mark.parametrize("two_sided", [True, False])
def test_power_matches_enumeration_over_paired_tables(n, p11, p10, p01, two_sided):
    expected = _enumerated_power(n, p11, p10, p01, 0.05, two_sided)
    assert expected > 0.01  # each case has real power to compare
    assert mcnemar_power(n, p10 + p01, p01 - p10, 0.05, two_sided=two_sided) == pytest.approx(expected, rel=1e-9)


def test_power_does_not_depend_on_how_concordant_pairs_split():
    # only the discordant pairs enter the test: moving mass between n11 and n00 leaves power alone
    assert _enumerated_power(15, 0.1, 0.1, 0.3, 0.05) == pytest.approx(_enumerated_power(15, 0.5, 0.1, 0.3, 0.05))


def test_sample_size_is_the_first_n_reaching_the_power():
    n = mcnemar_sample_size(0.2, 0.3, alpha=0.05, power=0.8)
    assert _enumerated_power(n, 0.4, 0.05, 0.25, 0.05) >= 0.8
    assert all(_enumerated_power(m, 0.4, 0.05, 0.25, 0.05) < 0.8 for m in range(1, n))


def test_sample_size_for_one_point():
    # the paper's typical gain: ~1 point at 8% discordant pairs needs thousands of paired episodes
    n = mcnemar_sample_size(0.01, 0.08)
    assert mcnemar_power(n, 0.08, 0.01) >= 0.8 > mcnemar_power(n - 1, 0.08, 0.01)
    assert 6000 < n < 7000  # Connor's normal approximation: 6277
    assert mcnemar_sample_size(0.01, 0.08, two_sided=False) < n


def test_min_detectable_difference_inverts_the_power():
    mdd = min_detectable_difference(500, 0.1)
    assert mcnemar_power(500, 0.1, mdd) >= 0.8 > mcnemar_power(500, 0.1, mdd - 2e-5)
    assert min_detectable_difference(500, 0.1, two_sided=False) < mdd
    assert min_detectable_difference(2000, 0.1) < mdd  # more episodes detect less
    assert min_detectable_difference(20, 0.05) is None  # one discordant pair expected: nothing is detectable
    assert min_detectable_difference(0, 0.1) is None and min_detectable_difference(100, 0.0) is None


@pytest.mark.parametrize("call, message", [
    (lambda: mcnemar_power(10, 0.05, 0.1), "needs a discordance rate of at least 0.1"),
    (lambda: mcnemar_power(10, 0.0, 0.0), "discordance rate must lie in"),
    (lambda: mcnemar_sample_size(0.0, 0.1), "must not be 0"),
    (lambda: mcnemar_sample_size(0.01, 0.1, power=1.0), "power must lie in"),
    (lambda: mcnemar_sample_size(0.01, 0.1, alpha=0.0), "alpha must lie in"),
    (lambda: mcnemar_sample_size(0.0001, 1.0), "needs more than 100000 paired episodes"),
])
def test_planning_refuses_impossible_inputs(call, message):
    with pytest.raises(UserError, match=message):
        call()
