"""ppo_core.sharing.stats against distributions whose answers are known (normal groups with a known shift)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm

from ppo_core.sharing import stats


def _normal_groups(shift: float, n: int = 30, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(shift, 1.0, n), rng.normal(0.0, 1.0, n)


def test_mean_interval_covers_the_truth_and_has_the_width_theory_predicts() -> None:
    a, b = _normal_groups(1.0)
    for sample, truth in ((a, 1.0), (b, 0.0)):
        est = stats.mean_estimate(sample)
        assert est.point == pytest.approx(sample.mean())
        assert est.low < truth < est.high, f"{est} misses the true mean {truth}"
        # sd 1, n 30: a 95% interval is about 2 * 1.96 / sqrt(30) = 0.72 wide (percentile: a little less)
        assert 0.5 < est.high - est.low < 0.9, f"{est} is not the width a 95% interval of 30 values has"


def test_interval_of_the_mean_difference_covers_the_known_shift_and_excludes_zero() -> None:
    a, b = _normal_groups(1.0)
    est = stats.interval_estimate((a, b), lambda x, y, axis: x.mean(axis=axis) - y.mean(axis=axis))
    assert est.low < 1.0 < est.high
    assert est.low > 0.0, f"a shift of one sd over 30 runs each must be detected: {est}"
    assert est.high - est.low < 1.3


def test_mean_intervals_cover_about_95_percent_of_the_time() -> None:
    """The interval is really a 95% one: over 200 fresh samples it covers the truth ~95% of the time."""
    rng = np.random.default_rng(7)
    covered = sum(stats.mean_estimate(rng.normal(3.0, 2.0, 30), n_resamples=2000, seed=i).contains(3.0)
                  for i in range(200))
    assert 0.88 <= covered / 200 <= 0.99, f"covered the true mean {covered} times of 200"


def test_probability_of_improvement_matches_the_analytic_value() -> None:
    """For N(mu + d, 1) against N(mu, 1), P(X > Y) = Phi(d / sqrt(2))."""
    d = 1.0
    truth = float(norm.cdf(d / math.sqrt(2)))  # 0.760
    a, b = _normal_groups(d)
    est = stats.probability_of_improvement(a, b)
    pairs = (a[:, None] > b[None, :]).mean() + 0.5 * (a[:, None] == b[None, :]).mean()
    assert est.point == pytest.approx(pairs)  # the Mann-Whitney U / (n_a n_b) is the pairwise win rate
    assert est.low < truth < est.high, f"{est} misses the analytic {truth:.3f}"
    assert est.low > 0.5 and est.high - est.low < 0.35


@pytest.mark.slow
def test_probability_of_improvement_covers_the_analytic_value_about_95_percent_of_the_time() -> None:
    truth = float(norm.cdf(0.5 / math.sqrt(2)))
    rng = np.random.default_rng(11)
    covered = 0
    for i in range(100):
        est = stats.probability_of_improvement(rng.normal(0.5, 1, 30), rng.normal(0, 1, 30), n_resamples=2000, seed=i)
        covered += est.contains(truth)
    assert 0.85 <= covered / 100 <= 1.0, f"covered P(A > B) = {truth:.3f} {covered} times of 100"


def test_ties_count_half() -> None:
    assert stats.probability_of_improvement([1, 2, 3], [1, 2, 3]).point == pytest.approx(0.5)
    assert stats.probability_of_improvement([2, 2, 2], [1, 2, 3]).point == pytest.approx(0.5)
    assert stats.probability_of_improvement([3, 4, 5], [1, 2, 3]).point == pytest.approx(8.5 / 9)


def test_identical_groups_give_no_clear_difference() -> None:
    same = np.array([10.0, 12.0, 15.0, 9.0, 11.0])
    est = stats.probability_of_improvement(same, same.copy())
    assert est.point == pytest.approx(0.5) and est.contains(0.5)
    assert stats.verdict(est, 5, 5).startswith("No clear difference between A and B: P(A > B) = 0.50 [")
    a, b = (np.random.default_rng(3).normal(0, 1, (2, 20)))  # two draws from one distribution
    est = stats.probability_of_improvement(a, b)
    assert est.contains(0.5)
    assert stats.verdict(est, 20, 20).startswith("No clear difference")


def test_verdict_sentences() -> None:
    a, b = _normal_groups(1.5, n=8)
    est = stats.probability_of_improvement(a, b)
    assert est.low > 0.5
    text = stats.verdict(est, 8, 8, a="A", b="B", a_label="group 1", b_label="group 2")
    assert text == f"A (group 1) beats B (group 2): P(A > B) = {est.text()} over 8 seeds each."
    flipped = stats.probability_of_improvement(b, a)
    assert stats.verdict(flipped, 8, 8).startswith("B beats A: P(A > B) = ")
    assert stats.verdict(est, 4, 4).endswith("over 4 seeds each (with under 5 seeds the interval is optimistic).")
    assert "over 6 and 8 seeds" in stats.verdict(est, 6, 8)


def test_too_few_runs_give_no_verdict() -> None:
    est = stats.probability_of_improvement([5.0, 6.0], [1.0, 2.0])
    assert stats.verdict(est, 2, 2) == "A vs B: not enough runs to tell (need at least 3 seeds per group, have 2)."
    assert "have 5 and 1" in stats.verdict(stats.probability_of_improvement([1, 2, 3, 4, 5], [1.0]), 5, 1)


def test_iqm_of_known_samples() -> None:
    assert stats.iqm(np.arange(100.0)) == pytest.approx(49.5)  # the mean of 25..74
    # 8 values: the lowest two and the highest two are dropped, one outlier cannot move it
    assert stats.iqm(np.array([1, 2, 3, 4, 100, 200, 300, 1e9])) == pytest.approx((3 + 4 + 100 + 200) / 4)
    est = stats.iqm_estimate(np.arange(100.0))
    assert est.point == pytest.approx(49.5) and est.low < 49.5 < est.high and est.high - est.low < 20


def test_iqm_interval_shrugs_off_an_outlier_the_mean_does_not() -> None:
    a, _ = _normal_groups(0.0, n=20)
    spoiled = np.append(a, 1000.0)
    assert stats.iqm_estimate(spoiled).high < 2.0
    assert stats.mean_estimate(spoiled).point > 40.0


def test_performance_profile_by_hand() -> None:
    profile = stats.performance_profile({"a": [1, 2, 3, 4], "b": [2, 2, 10]}, [0, 1, 2, 2.5, 4, 10])
    np.testing.assert_allclose(profile["a"], [1, 0.75, 0.5, 0.5, 0, 0])
    np.testing.assert_allclose(profile["b"], [1, 1, 1 / 3, 1 / 3, 1 / 3, 0])
    taus = stats.profile_taus({"a": [1, 2, 3, 4], "b": [2, 2, 10]}, points=11)
    assert len(taus) == 11 and taus[0] < 1 and taus[-1] > 10


def test_results_are_repeatable_and_the_seed_matters() -> None:
    a, b = _normal_groups(0.3, n=10)
    assert stats.probability_of_improvement(a, b, seed=4) == stats.probability_of_improvement(a, b, seed=4)
    assert stats.mean_estimate(a, seed=1) != stats.mean_estimate(a, seed=2)


def test_degenerate_samples() -> None:
    one = stats.mean_estimate([3.0])
    assert one.point == 3.0 and not one.has_interval and one.text() == "3.00"
    assert math.isnan(stats.mean_estimate([]).point)
    flat = stats.mean_estimate([500.0, 500.0, 500.0])  # every CartPole seed at the cap
    assert (flat.low, flat.point, flat.high) == (500.0, 500.0, 500.0)
    apart = stats.probability_of_improvement([7, 8, 9], [1, 2, 3])
    assert (apart.low, apart.high) == (1.0, 1.0)
    with pytest.raises(ValueError, match="finite"):
        stats.mean_estimate([1.0, math.nan])
