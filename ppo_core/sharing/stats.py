"""Statistics for "did my change help?": interval estimates over seeds, in the manner of rliable.

One score per training run (a seed), several runs per configuration (a group). Following Agarwal et al.,
"Deep RL at the Edge of the Statistical Precipice" (NeurIPS 2021), the aggregate scores are the mean and
the IQM (interquartile mean: robust to one lucky or collapsed seed, yet less noisy than the median), each
with a 95% bootstrap confidence interval; two groups are compared by the probability of improvement
P(A > B) with its interval, and the whole score distribution by a performance profile.

Resampling is ``scipy.stats.bootstrap`` (a well-kept implementation, no hand-written loops): with several
samples it resamples each one independently, i.e. stratified by group, as rliable's stratified bootstrap
does across runs of one task. Intervals are percentile intervals (rliable's default): BCa is undefined
(NaN) when a resampled statistic is constant, which is common here (every CartPole seed scoring 500, or
two groups that do not overlap). Every function is seeded, so the same scores always give the same numbers.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats as sps

#: Fewer runs than this per group and no verdict is given. With 2 seeds a bootstrap has only 3 distinct
#: resamples per group and P(A > B) takes 5 values, so its "interval" says nothing; 3 is the least at which
#: resampling varies at all (10 distinct resamples per group, P(A > B) on a grid of 1/9).
MIN_SEEDS = 3
#: Below this many runs per group a verdict is still given, but flagged: a percentile bootstrap of a handful
#: of values cannot see beyond them (two groups that do not overlap give the interval [1, 1]).
FEW_SEEDS = 5
CONFIDENCE = 0.95
N_RESAMPLES = 9999  # scipy's default; ~0.1 s for two groups of 30, so the Monte Carlo error is negligible
SEED = 0
IQM_TRIM = 0.25  # the interquartile mean drops the lowest and the highest quarter of the scores

Statistic = Callable[..., np.ndarray]


@dataclass(frozen=True)
class Estimate:
    """A point estimate with its confidence interval (NaN bounds: fewer than two values to resample)."""

    point: float
    low: float
    high: float

    @property
    def has_interval(self) -> bool:
        return math.isfinite(self.low) and math.isfinite(self.high)

    def contains(self, value: float) -> bool:
        return self.has_interval and self.low <= value <= self.high

    def text(self, digits: int = 2) -> str:
        """``0.83 [0.71, 0.92]``, or just the point when there is no interval."""
        if not math.isfinite(self.point):
            return "—"
        if not self.has_interval:
            return f"{self.point:.{digits}f}"
        return f"{self.point:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"


def _as_sample(values: Sequence[float] | np.ndarray) -> np.ndarray:
    sample = np.asarray(values, dtype=float).ravel()
    if not np.isfinite(sample).all():
        raise ValueError("scores must be finite numbers (drop runs without a score first)")
    return sample


# ---------------------------------------------------------------------- statistics (vectorised over `axis`)
def mean(x: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean(x, axis=axis)


def iqm(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """Interquartile mean: the mean of the middle 50% of the scores (``scipy.stats.trim_mean(x, 0.25)``)."""
    return sps.trim_mean(x, IQM_TRIM, axis=axis)


def improvement_probability(a: np.ndarray, b: np.ndarray, axis: int = -1) -> np.ndarray:
    """P(X > Y) for X drawn from ``a`` and Y from ``b``, ties counting 1/2: the Mann-Whitney U of ``a``
    divided by n_a n_b (the U statistic itself is scipy's; its p-value is not used)."""

    u = sps.mannwhitneyu(a, b, axis=axis, method="asymptotic").statistic
    return np.asarray(u) / (np.shape(a)[axis] * np.shape(b)[axis])


# ---------------------------------------------------------------------- interval estimates
def interval_estimate(samples: Sequence[Sequence[float] | np.ndarray], statistic: Statistic, *,
                      confidence: float = CONFIDENCE, n_resamples: int = N_RESAMPLES, seed: int = SEED) -> Estimate:
    """``statistic(*samples)`` with a percentile bootstrap interval, each sample resampled on its own.

    ``statistic`` takes one array per sample and an ``axis`` keyword (it is called on whole batches of
    resamples). A sample of fewer than two values has nothing to resample: NaN bounds.
    """
    arrays = tuple(_as_sample(s) for s in samples)
    if not arrays or any(len(a) == 0 for a in arrays):
        return Estimate(math.nan, math.nan, math.nan)
    point = float(statistic(*arrays, axis=-1))
    if any(len(a) < 2 for a in arrays):
        return Estimate(point, math.nan, math.nan)

    result = sps.bootstrap(arrays, statistic, n_resamples=n_resamples, confidence_level=confidence,
                           method="percentile", vectorized=True, axis=-1, rng=np.random.default_rng(seed))
    low, high = (float(v) for v in result.confidence_interval)
    # Floating-point noise can put a bound a hair past the point when the bootstrap distribution is flat.
    return Estimate(point, min(low, point), max(high, point))


def mean_estimate(scores: Sequence[float] | np.ndarray, **options: float) -> Estimate:
    return interval_estimate((scores,), mean, **options)


def iqm_estimate(scores: Sequence[float] | np.ndarray, **options: float) -> Estimate:
    return interval_estimate((scores,), iqm, **options)


def probability_of_improvement(a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray,
                               **options: float) -> Estimate:
    """P(A > B) (a run of A scores higher than a run of B; ties 1/2) with a stratified bootstrap interval."""
    return interval_estimate((a, b), improvement_probability, **options)


# ---------------------------------------------------------------------- performance profiles
def profile_taus(groups: Mapping[str, Sequence[float]], points: int = 101) -> np.ndarray:
    """A grid of score thresholds spanning every score shown (a little past both ends)."""
    values = np.concatenate([_as_sample(v) for v in groups.values()]) if groups else np.empty(0)
    if not len(values):
        return np.linspace(0.0, 1.0, points)
    low, high = float(values.min()), float(values.max())
    pad = 0.05 * (high - low) if high > low else max(1.0, 0.05 * abs(high))
    return np.linspace(low - pad, high + pad, points)


def performance_profile(groups: Mapping[str, Sequence[float]], taus: Sequence[float] | np.ndarray
                        ) -> dict[str, np.ndarray]:
    """For each group, the fraction of its runs scoring strictly above each threshold tau."""
    grid = np.asarray(taus, dtype=float)
    out = {}
    for name, scores in groups.items():
        sample = _as_sample(scores)
        out[name] = (sample[:, None] > grid[None, :]).mean(axis=0) if len(sample) else np.full(len(grid), np.nan)
    return out


# ---------------------------------------------------------------------- the sentence
def _seeds(n_a: int, n_b: int) -> str:
    return f"{n_a} seeds each" if n_a == n_b else f"{n_a} and {n_b} seeds"


def verdict(poi: Estimate | None, n_a: int, n_b: int, *, a: str = "A", b: str = "B", a_label: str = "",
            b_label: str = "") -> str:
    """One sentence: who beats whom by P(A > B), or that it is unclear, or that there are too few runs.

    ``a``/``b`` are the short names used inside P(...); a label, if given, follows the name in the lead
    ("A (group 2) beats B (group 4): ..."). "Beats" means the whole interval lies on one side of 1/2 (no
    difference); below :data:`MIN_SEEDS` runs in either group nothing is concluded.
    """
    lead_a = f"{a} ({a_label})" if a_label else a
    lead_b = f"{b} ({b_label})" if b_label else b
    if min(n_a, n_b) < MIN_SEEDS or poi is None or not poi.has_interval:
        have = str(n_a) if n_a == n_b else f"{n_a} and {n_b}"
        return (f"{lead_a} vs {lead_b}: not enough runs to tell (need at least {MIN_SEEDS} seeds per group, "
                f"have {have}).")
    evidence = f"P({a} > {b}) = {poi.text()} over {_seeds(n_a, n_b)}"
    if min(n_a, n_b) < FEW_SEEDS:
        evidence += f" (with under {FEW_SEEDS} seeds the interval is optimistic)"
    if poi.low > 0.5:
        return f"{lead_a} beats {lead_b}: {evidence}."
    if poi.high < 0.5:
        return f"{lead_b} beats {lead_a}: {evidence}."
    return f"No clear difference between {lead_a} and {lead_b}: {evidence}."
