"""Statistics for success rates on paired episodes.

- Wilson score intervals for one success rate.
- The exact McNemar test (two-sided and one-sided) on the discordant pairs of two runs that
  share episode keys. Pooling discordant pairs over tasks or suites gives the exact test over
  all pairs: every pair is its own stratum, so no further stratification is needed.
- Newcombe's hybrid score interval (method 10 of Newcombe 1998, Stat Med 17:2635) for the
  difference of two paired success rates.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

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
