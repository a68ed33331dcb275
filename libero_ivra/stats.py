"""Statistics for success rates on paired episodes.

- Wilson score intervals for one success rate.
- The exact McNemar test (two-sided and one-sided) on the discordant pairs of two runs that
  share episode keys. Pooling discordant pairs over tasks or suites gives the exact test over
  all pairs: every pair is its own stratum, so no further stratification is needed.
- Newcombe's hybrid score interval (method 10 of Newcombe 1998, Stat Med 17:2635) for the
  difference of two paired success rates.
- Holm's step-down adjustment for a family of tests (the cells of a sweep).
- Planning: the exact McNemar test's power, the sample size it needs, and the smallest paired
  difference a sample can detect.
"""

from __future__ import annotations

import functools
import math
import statistics
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from libero_ivra.errors import UserError

Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion, as fractions ``(low, high)``."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def _binom_half_upper_tail(n: int, k: int) -> float:
    """``P[X >= k]`` for ``X ~ Binomial(n, 1/2)``, exactly."""
    if k <= 0:
        return 1.0
    return sum(math.comb(n, i) for i in range(k, n + 1)) / 2**n


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value from the discordant pair counts ``b`` and ``c``.

    Under the null each discordant pair is a fair coin: p = min(1, 2 * P[Binom(b+c, 1/2) <= min(b, c)]).
    """
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def mcnemar_exact_greater(b: int, c: int) -> float:
    """One-sided exact McNemar p-value for the alternative that ``b`` pairs outnumber ``c`` pairs.

    p = P[Binom(b+c, 1/2) >= b]. With ``b`` = (A success, B failure) and ``c`` = (A failure,
    B success) this tests "B is worse than A"; swap the arguments to test "B is better".
    """
    return _binom_half_upper_tail(b + c, b)


@dataclass(frozen=True)
class PairedTable:
    """The 2x2 table of paired outcomes of runs A and B on shared episode keys."""

    both: int  # A success, B success
    a_only: int  # A success, B failure (the discordant count b)
    b_only: int  # A failure, B success (the discordant count c)
    neither: int  # both failed

    @classmethod
    def from_outcomes(cls, pairs: Iterable[tuple[bool, bool]]) -> "PairedTable":
        counts = [0, 0, 0, 0]
        for a, b in pairs:
            counts[(0 if a else 2) + (0 if b else 1)] += 1
        return cls(counts[0], counts[1], counts[2], counts[3])

    def __add__(self, other: "PairedTable") -> "PairedTable":
        return PairedTable(self.both + other.both, self.a_only + other.a_only, self.b_only + other.b_only,
                           self.neither + other.neither)

    @property
    def n(self) -> int:
        return self.both + self.a_only + self.b_only + self.neither

    @property
    def successes_a(self) -> int:
        return self.both + self.a_only

    @property
    def successes_b(self) -> int:
        return self.both + self.b_only

    @property
    def delta(self) -> float:
        """Success rate of B minus success rate of A (a fraction); 0 for an empty table."""
        return (self.b_only - self.a_only) / self.n if self.n else 0.0


def paired_difference_interval(table: PairedTable, z: float = Z95) -> tuple[float, float]:
    """Newcombe's hybrid score interval (method 10) for ``rate_B - rate_A`` on paired data.

    It combines the Wilson intervals of both rates with the correlation of the pairs:
    ``phi = (n11*n00 - n10*n01) / sqrt(product of the four margins)``, where a positive
    numerator is first reduced by ``n/2`` (floored at 0) as Newcombe specifies, and phi = 0
    when a margin is empty. Returns fractions ``(low, high)`` clipped to [-1, 1].
    """
    n = table.n
    if n == 0:
        return (-1.0, 1.0)
    pa, pb = table.successes_a / n, table.successes_b / n
    la, ua = wilson_interval(table.successes_a, n, z)
    lb, ub = wilson_interval(table.successes_b, n, z)
    margins = ((table.both + table.a_only) * (table.b_only + table.neither)
               * (table.both + table.b_only) * (table.a_only + table.neither))
    cross = table.both * table.neither - table.a_only * table.b_only
    if cross > 0:
        cross = max(cross - n / 2, 0.0)
    phi = cross / math.sqrt(margins) if margins else 0.0
    delta = pb - pa
    below = math.sqrt(max(0.0, (pb - lb) ** 2 - 2 * phi * (pb - lb) * (ua - pa) + (ua - pa) ** 2))
    above = math.sqrt(max(0.0, (ub - pb) ** 2 - 2 * phi * (ub - pb) * (pa - la) + (pa - la) ** 2))
    return (max(-1.0, delta - below), min(1.0, delta + above))


def holm_adjust(p_values: list[float]) -> list[float]:
    """Holm's step-down adjusted p-values (family-wise error control), in the order given."""
    order = sorted(range(len(p_values)), key=lambda i: p_values[i])
    adjusted = [1.0] * len(p_values)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(p_values) - rank) * p_values[i]))
        adjusted[i] = running
    return adjusted


# Power of the exact McNemar test, conditional on the discordant pairs.
#
# With n paired episodes, discordance rate d = P(A and B disagree) and effect e = rate_B - rate_A,
# a pair is discordant in B's favour with probability (d + e) / 2 and in A's favour with (d - e) / 2.
# The discordant count D is Binomial(n, d); given D, the pairs favouring B are Binomial(D, q) with
# q = (d + e) / (2d). The exact test rejects on D alone (its critical counts depend only on D and
# alpha), so power = sum_D P[D] * P[reject | D]. Binomial sums skip the counts beyond 15 standard
# deviations plus 20 from the mean, whose total probability is below 1e-20.

MAX_PLANNED_EPISODES = 100_000  # 200 LIBERO suites of 500 episodes


class _LogFactorials:
    """log(k!) for k = 0..size (at least), grown on demand by doubling."""

    def __init__(self) -> None:
        self.table = np.zeros(1)

    def upto(self, size: int) -> np.ndarray:
        if size >= len(self.table):
            k = np.arange(1, max(size, 2 * len(self.table)) + 1, dtype=np.float64)
            self.table = np.concatenate([[0.0], np.cumsum(np.log(k))])
        return self.table


_LOG_FACT = _LogFactorials()


def _binom_pmf(n: int, p: float, lo: int, hi: int) -> np.ndarray:
    """``P[Binomial(n, p) = k]`` for k = lo..hi (inclusive)."""
    k = np.arange(lo, hi + 1)
    if p <= 0.0 or p >= 1.0:
        return (k == (0 if p <= 0.0 else n)).astype(np.float64)
    lf = _LOG_FACT.upto(n)
    return np.exp(lf[n] - lf[k] - lf[n - k] + k * math.log(p) + (n - k) * math.log1p(-p))


def _window(n: int, p: float) -> tuple[int, int]:
    """The counts of Binomial(n, p) within 15 standard deviations plus 20 of the mean."""
    spread = 15 * math.sqrt(n * p * (1 - p)) + 20
    return max(0, math.floor(n * p - spread)), min(n, math.ceil(n * p + spread))


def _upper_tail(n: int, p: float, k: int) -> float:
    """``P[Binomial(n, p) >= k]``."""
    lo, hi = _window(n, p)
    lo = max(lo, k)
    return float(_binom_pmf(n, p, lo, hi).sum()) if lo <= hi else 0.0


@functools.lru_cache(maxsize=None)
def _critical_count(d: int, alpha: float, two_sided: bool) -> int:
    """Smallest count c of one side that the exact McNemar test rejects with ``d`` discordant pairs.

    Two-sided, the test rejects when either side reaches c (p = 2 P[Binom(d, 1/2) >= c] <= alpha);
    one-sided, when B's side does (p = P[Binom(d, 1/2) >= c] <= alpha). Returns d + 1 when no count
    is significant.
    """
    factor = 2.0 if two_sided else 1.0
    start = d // 2 + 1 if two_sided else 0
    lo, hi = _window(d, 0.5)
    lo = max(lo, start)
    if lo > hi:
        return d + 1
    tails = np.cumsum(_binom_pmf(d, 0.5, lo, hi)[::-1])[::-1]  # P[X >= c] for c = lo..hi
    below = np.nonzero(factor * tails <= alpha)[0]
    return lo + int(below[0]) if below.size else d + 1


def _check_rates(discordance: float, effect: float, alpha: float) -> None:
    if not math.isfinite(effect):
        raise UserError(f"the effect must be a finite number of points, got {100 * effect:g}")
    if not 0.0 < discordance <= 1.0:
        raise UserError(f"the discordance rate must lie in (0, 1], got {discordance}")
    if not 0.0 < alpha < 1.0:
        raise UserError(f"alpha must lie in (0, 1), got {alpha}")
    if abs(effect) > discordance:
        raise UserError(f"an effect of {100 * abs(effect):g} points needs a discordance rate of at least "
                        f"{abs(effect):g} (every discordant pair favouring one side), got {discordance:g}")


class _RejectionByDiscordant:
    """``P[the exact McNemar test rejects | D discordant pairs]`` for D = 0, 1, ..., grown on demand."""

    def __init__(self, q: float, alpha: float, two_sided: bool) -> None:
        self.q, self.alpha, self.two_sided = q, alpha, two_sided
        self.values = np.zeros(0)

    def upto(self, d_max: int) -> np.ndarray:
        if d_max >= len(self.values):
            more = [self._at(d) for d in range(len(self.values), max(d_max + 1, 2 * len(self.values)))]
            self.values = np.concatenate([self.values, more])
        return self.values

    def _at(self, d: int) -> float:
        k = _critical_count(d, self.alpha, self.two_sided)
        reject = _upper_tail(d, self.q, k)
        if self.two_sided and k <= d:
            reject += _upper_tail(d, 1.0 - self.q, k)  # A's side reaching k
        return min(1.0, reject)


def _power(n: int, discordance: float, rejection: _RejectionByDiscordant) -> float:
    lo, hi = _window(n, discordance)
    return float(np.dot(_binom_pmf(n, discordance, lo, hi), rejection.upto(hi)[lo:hi + 1]))


def mcnemar_power(n: int, discordance: float, effect: float, alpha: float = 0.05, *,
                  two_sided: bool = True) -> float:
    """Power of the exact McNemar test on ``n`` paired episodes.

    ``discordance``: the rate of pairs where A and B disagree; ``effect``: rate_B - rate_A (both
    fractions). Two-sided by default; one-sided tests "B better than A" (for "B worse", by
    symmetry, the power of -effect is the same).
    """
    _check_rates(discordance, effect, alpha)
    q = (discordance + effect) / (2 * discordance)
    return _power(n, discordance, _RejectionByDiscordant(q, alpha, two_sided))


def mcnemar_sample_size(effect: float, discordance: float, alpha: float = 0.05, power: float = 0.8, *,
                        two_sided: bool = True) -> int:
    """The smallest number of paired episodes whose exact McNemar test reaches ``power``.

    Power is not monotone in n (the test is discrete): this is the first n that reaches it.
    """
    _check_rates(discordance, effect, alpha)
    if effect == 0:
        raise UserError("the effect to detect must not be 0")
    if not 0.0 < power < 1.0:
        raise UserError(f"the power must lie in (0, 1), got {power}")
    too_many = UserError(f"detecting {100 * abs(effect):g} points at discordance {100 * discordance:g} points needs "
                         f"more than {MAX_PLANNED_EPISODES} paired episodes; plan for a larger effect")
    if _connor_sample_size(abs(effect), discordance, alpha, power, two_sided) > MAX_PLANNED_EPISODES:
        raise too_many  # the scan below would only confirm it, slowly
    q = (discordance + abs(effect)) / (2 * discordance)
    rejection = _RejectionByDiscordant(q, alpha, two_sided)
    for n in range(1, MAX_PLANNED_EPISODES + 1):
        if _power(n, discordance, rejection) >= power:
            return n
    raise too_many


def _connor_sample_size(effect: float, discordance: float, alpha: float, power: float, two_sided: bool) -> float:
    """Connor's (1987, Biometrics 43:207) normal approximation of the paired sample size."""
    if effect * effect == 0.0:  # an effect so small its square underflows: no sample size reaches it
        return math.inf
    z = statistics.NormalDist()
    level = 1 - alpha / 2 if two_sided else 1 - alpha
    z_alpha = math.inf if level >= 1.0 else z.inv_cdf(level)  # an alpha below float64's resolution near 1
    z_beta = z.inv_cdf(power)
    return (z_alpha * math.sqrt(discordance) + z_beta * math.sqrt(discordance - effect**2)) ** 2 / effect**2


def min_detectable_difference(n: int, discordance: float, alpha: float = 0.05, power: float = 0.8, *,
                              two_sided: bool = True) -> float | None:
    """The smallest effect |rate_B - rate_A| (a fraction) that ``n`` paired episodes detect with ``power``.

    The exact McNemar test at ``alpha`` (two-sided by default, else one-sided in the effect's
    direction), at the given discordance rate. None when no effect up to the discordance itself
    (every discordant pair favouring one side) reaches the power, or when there are no pairs or
    no discordance.
    """
    if n <= 0 or discordance <= 0.0:
        return None
    discordance = min(discordance, 1.0)

    def reaches(effect: float) -> bool:
        return mcnemar_power(n, discordance, effect, alpha, two_sided=two_sided) >= power

    if not reaches(discordance):
        return None
    lo, hi = 0.0, discordance
    while hi - lo > 1e-5:
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if reaches(mid) else (mid, hi)
    return hi
