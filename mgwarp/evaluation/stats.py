"""Success counts and their uncertainty: the Wilson score interval, tests for a difference of two success rates, and the
interval of an average over tasks. Standard library only (``math``), so tables and ``mg compare`` need no SciPy.

Rates are fractions in [0, 1] here; the tables show them in percent.
"""

from __future__ import annotations

import math

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile: two-sided 95 % intervals and 5 % tests


def _check_counts(k, n, what: str = "counts") -> tuple[int, int]:
    """(k, n) as ints when 0 <= k <= n and n >= 1; a ValueError saying what was wrong otherwise."""
    if isinstance(k, bool) or isinstance(n, bool) or int(k) != k or int(n) != n:
        raise ValueError(f"{what}: expected integer successes and episodes, got {k!r} of {n!r}")
    k, n = int(k), int(n)
    if n < 1:
        raise ValueError(f"{what}: no episodes (n={n}); a success rate needs at least one episode")
    if not 0 <= k <= n:
        raise ValueError(f"{what}: expected 0 <= successes <= episodes, got {k} of {n}")
    return k, n


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval (lo, hi) of the success probability after ``k`` successes in ``n`` episodes.

    Unlike the normal approximation p ± z·sqrt(p(1-p)/n) it keeps inside [0, 1] and does not collapse to a point at
    0 or n successes (0 of 10 gives [0, 0.278]). ``n`` = 0 is refused: no episodes say nothing about the rate."""
    k, n = _check_counts(k, n, "wilson")
    p, z2 = k / n, z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    # exact ends at 0 and n successes (the formula gives them up to rounding)
    lo = 0.0 if k == 0 else max(0.0, centre - half)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return lo, hi


def two_proportion_test(k1: int, n1: int, k2: int, n2: int) -> tuple[float, float]:
    """Pooled two-sided z-test of p1 = p2 for independent samples: (z, p-value), z > 0 when the first rate is higher.

    z = (k1/n1 - k2/n2) / sqrt(p(1-p)(1/n1 + 1/n2)) with the pooled p = (k1+k2)/(n1+n2). When every episode of both
    succeeded or every one failed there is no evidence of a difference: (0, 1)."""
    k1, n1 = _check_counts(k1, n1, "two_proportion_test (first)")
    k2, n2 = _check_counts(k2, n2, "two_proportion_test (second)")
    p = (k1 + k2) / (n1 + n2)
    if p in (0.0, 1.0):
        return 0.0, 1.0
    z = (k1 / n1 - k2 / n2) / math.sqrt(p * (1 - p) * (1 / n1 + 1 / n2))
    return z, math.erfc(abs(z) / math.sqrt(2))


def fisher_exact(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided p-value of Fisher's exact test of the 2x2 table [[k1, n1-k1], [k2, n2-k2]].

    Conditional on the total successes, the first sample's count is hypergeometric; the p-value sums the probabilities of
    every table no more likely than the observed one (with SciPy's relative tolerance of 1e-7 for ties). Exact at any n,
    so it is the test to read when few episodes were run."""
    k1, n1 = _check_counts(k1, n1, "fisher_exact (first)")
    k2, n2 = _check_counts(k2, n2, "fisher_exact (second)")
    s, total = k1 + k2, n1 + n2
    denom = math.comb(total, s)
    probs = {x: math.comb(n1, x) * math.comb(n2, s - x) / denom for x in range(max(0, s - n2), min(s, n1) + 1)}
    seen = probs[k1] * (1 + 1e-7)
    return min(1.0, sum(q for q in probs.values() if q <= seen))


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value for paired outcomes: ``b`` pairs where only the first succeeded, ``c`` where only
    the second did (the pairs where both agree carry no information). Under p1 = p2, b ~ Binomial(b + c, 1/2)."""
    if isinstance(b, bool) or isinstance(c, bool) or int(b) != b or int(c) != c or b < 0 or c < 0:
        raise ValueError(f"mcnemar_exact: expected non-negative integer counts of discordant pairs, got {b!r} and {c!r}")
    m = int(b) + int(c)
    if m == 0:
        return 1.0
    tail = sum(math.comb(m, i) for i in range(min(b, c) + 1)) / 2**m
    return min(1.0, 2 * tail)


def average_interval(counts: list[tuple[int, int]], z: float = Z95) -> dict:
    """The average success rate over tasks and its interval, from per-task (successes, episodes).

    The average is always the mean of the task rates (the paper's "Average"); its interval:

    * ``pooled``: every task has the same number of episodes. The mean of the rates is then the pooled rate K/N over all
      N episodes, and the interval is Wilson's for K of N. This treats the N episodes as one sample of the average
      task's rate; since the tasks' rates differ, the true spread of the mean is at most this (Wilson of the pooled count
      is conservative, never too narrow).
    * ``stratified``: the tasks have different episode counts. The mean of the rates with a normal interval whose
      variance is sum(p̃_i(1-p̃_i)/ñ_i) / T² over the T tasks, with Agresti–Coull-adjusted p̃_i = (k_i + z²/2)/(n_i + z²),
      ñ_i = n_i + z² (so a task at 0 % or 100 % still contributes its uncertainty), clipped to [0, 1].

    Returns {"successes": K, "episodes": N, "rate", "lo", "hi" (fractions), "method": "pooled" | "stratified"}.
    """
    if not counts:
        raise ValueError("average_interval: no tasks were evaluated")
    counts = [_check_counts(k, n, "average_interval") for k, n in counts]
    K, N = sum(k for k, _ in counts), sum(n for _, n in counts)
    rate = sum(k / n for k, n in counts) / len(counts)
    if len({n for _, n in counts}) == 1:
        lo, hi = wilson(K, N, z)
        return {"successes": K, "episodes": N, "rate": K / N, "lo": lo, "hi": hi, "method": "pooled"}
    z2 = z * z
    var = sum(((k + z2 / 2) / (n + z2)) * (1 - (k + z2 / 2) / (n + z2)) / (n + z2) for k, n in counts) / len(counts) ** 2
    half = z * math.sqrt(var)
    return {
        "successes": K,
        "episodes": N,
        "rate": rate,
        "lo": max(0.0, rate - half),
        "hi": min(1.0, rate + half),
        "method": "stratified",
    }


AVERAGE_NOTE = (
    "The interval of an average (category or Average row) is the Wilson interval of the pooled count when its "
    "tasks have equal episode counts (the mean of their rates is then the pooled rate); otherwise the mean of "
    "the task rates ± z·sqrt(Σ p̃(1-p̃)/ñ)/T with Agresti–Coull-adjusted task rates (marked *)."
)


__all__ = ["AVERAGE_NOTE", "Z95", "average_interval", "fisher_exact", "mcnemar_exact", "two_proportion_test", "wilson"]
