"""The statistics behind every success table and mg compare, against reference values (SciPy 1.17's
``binomtest(k, n).proportion_ci(method="wilson")``, ``fisher_exact``, ``norm.sf`` and ``binomtest`` for McNemar, written
here so the test needs no SciPy), edge cases and refusals."""

import math

import pytest

from mgwarp.evaluation import stats


@pytest.mark.parametrize(
    "k,n,lo,hi",
    [
        (23, 30, 0.5907167384187784, 0.8820761185551049),  # the example: 76.7 % [59.1, 88.2]
        (5, 10, 0.236593090512564, 0.7634069094874361),
        (81, 263, 0.2552885198782742, 0.36620957698280004),  # Newcombe (1998), Table I: 0.2553-0.3662
        (29, 30, 0.8332960900859083, 0.9940914096183875),
        (0, 10, 0.0, 0.27753279986288926),
        (10, 10, 0.7224672001371109, 1.0),
        (0, 1, 0.0, 0.7934506856227626),
        (1, 1, 0.20654931437723745, 1.0),
    ],
)
def test_wilson_matches_reference(k, n, lo, hi):
    got = stats.wilson(k, n)
    assert got == pytest.approx((lo, hi), abs=1e-12)
    assert 0.0 <= got[0] <= k / n <= got[1] <= 1.0


def test_wilson_ends_and_refusals():
    assert stats.wilson(0, 25)[0] == 0.0 and stats.wilson(25, 25)[1] == 1.0  # exact ends, not rounding noise
    assert stats.wilson(3, 4, z=1.0) != stats.wilson(3, 4)  # z is used (1 sigma is narrower)
    lo1, hi1 = stats.wilson(3, 4, z=1.0)
    lo2, hi2 = stats.wilson(3, 4)
    assert lo2 < lo1 and hi1 < hi2
    with pytest.raises(ValueError, match="no episodes"):
        stats.wilson(0, 0)
    with pytest.raises(ValueError, match="0 <= successes <= episodes, got 5 of 4"):
        stats.wilson(5, 4)
    with pytest.raises(ValueError, match="0 <= successes"):
        stats.wilson(-1, 4)
    with pytest.raises(ValueError, match="integer"):
        stats.wilson(1.5, 4)
    with pytest.raises(ValueError, match="integer"):
        stats.wilson(True, 4)


@pytest.mark.parametrize(
    "k1,n1,k2,n2,z,p",
    [
        (45, 100, 30, 100, 2.1908902300206647, 0.02845973691631055),
        (7, 10, 2, 10, 2.2473328748774732, 0.02461876138081522),
        (10, 30, 20, 30, -2.581988897471611, 0.009823274507519254),
        (3, 4, 1, 4, 1.414213562373095, 0.1572992070502852),
    ],
)
def test_two_proportion_test_matches_reference(k1, n1, k2, n2, z, p):
    got = stats.two_proportion_test(k1, n1, k2, n2)
    assert got == pytest.approx((z, p), rel=1e-12)
    # swapping the samples flips z and keeps p
    assert stats.two_proportion_test(k2, n2, k1, n1) == pytest.approx((-z, p), rel=1e-12)


def test_two_proportion_test_without_variation_and_refusals():
    assert stats.two_proportion_test(0, 5, 0, 7) == (0.0, 1.0)
    assert stats.two_proportion_test(5, 5, 7, 7) == (0.0, 1.0)
    assert stats.two_proportion_test(23, 30, 23, 30) == (0.0, 1.0)
    with pytest.raises(ValueError, match="second.*no episodes"):
        stats.two_proportion_test(1, 2, 0, 0)
    with pytest.raises(ValueError, match="first.*got 3 of 2"):
        stats.two_proportion_test(3, 2, 0, 1)


@pytest.mark.parametrize(
    "k1,n1,k2,n2,p",
    [
        (3, 4, 1, 4, 0.48571428571428565),  # Fisher's tea tasting
        (1, 10, 11, 14, 0.0027594561852200836),
        (45, 100, 30, 100, 0.040534006514982644),
        (7, 10, 2, 10, 0.06977851869492736),
        (0, 5, 5, 5, 0.007936507936507938),
        (10, 30, 20, 30, 0.01938318826178997),
        (23, 30, 23, 30, 1.0),
    ],
)
def test_fisher_exact_matches_reference(k1, n1, k2, n2, p):
    assert stats.fisher_exact(k1, n1, k2, n2) == pytest.approx(p, rel=1e-9)
    assert stats.fisher_exact(k2, n2, k1, n1) == pytest.approx(p, rel=1e-9)


def test_mcnemar_exact():
    assert stats.mcnemar_exact(1, 9) == 0.021484375  # 2 * (1 + 10) / 2**10; SciPy binomtest(1, 10).pvalue
    assert stats.mcnemar_exact(8, 3) == pytest.approx(0.2265625, rel=1e-12)
    assert stats.mcnemar_exact(0, 0) == 1.0 and stats.mcnemar_exact(4, 4) == 1.0
    with pytest.raises(ValueError, match="discordant"):
        stats.mcnemar_exact(-1, 2)


def test_average_interval_pooled_and_stratified():
    eq = stats.average_interval([(23, 30), (10, 30)])
    assert eq["method"] == "pooled" and (eq["successes"], eq["episodes"]) == (33, 60)
    assert eq["rate"] == pytest.approx(0.55) and (eq["lo"], eq["hi"]) == stats.wilson(33, 60)
    un = stats.average_interval([(10, 10), (3, 20)])
    assert un["method"] == "stratified" and (un["successes"], un["episodes"]) == (13, 30)
    assert un["rate"] == pytest.approx((1.0 + 0.15) / 2)  # the mean of the task rates, not 13/30
    # by hand: Agresti-Coull-adjusted variances of the two tasks, averaged over T = 2
    z2 = stats.Z95**2
    v = sum(((k + z2 / 2) / (n + z2)) * (1 - (k + z2 / 2) / (n + z2)) / (n + z2) for k, n in [(10, 10), (3, 20)]) / 4
    assert un["lo"] == pytest.approx(0.575 - stats.Z95 * math.sqrt(v)) and un["hi"] == pytest.approx(
        0.575 + stats.Z95 * math.sqrt(v)
    )
    assert un["lo"] == pytest.approx(0.45297583800370933) and un["hi"] == pytest.approx(0.6970241619962906)
    one = stats.average_interval([(0, 4)])
    assert one["method"] == "pooled" and one["lo"] == 0.0 and one["hi"] == pytest.approx(stats.wilson(0, 4)[1])
    with pytest.raises(ValueError, match="no tasks"):
        stats.average_interval([])
    with pytest.raises(ValueError, match="no episodes"):
        stats.average_interval([(1, 2), (0, 0)])
