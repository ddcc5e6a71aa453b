"""Statistics of the thesis's comparisons (§4.2): pivotal bootstrap confidence intervals and Welch's t-test."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def bootstrap_ci(
    sample: Sequence[float], confidence: float = 0.95, n_resamples: int = 10_000, seed: int = 0
) -> tuple[float, float, float]:
    """Mean and pivotal (basic) bootstrap confidence interval of the mean, as the thesis's bootstrap package.

    With theta the sample mean and q_a the a-quantile of the resampled means, the interval is
    ``[2 theta - q_{1 - alpha/2}, 2 theta - q_{alpha/2}]``.

    :param sample: the values (e.g. the final success rate of every seed)
    :param confidence: coverage of the interval
    :param n_resamples: bootstrap resamples (thesis: 10,000)
    :param seed: seed of the resampling
    :return: ``(mean, low, high)``; a single value gives a zero-width interval
    """
    values = np.asarray(sample, dtype=np.float64)
    if values.size == 0:
        raise ValueError("bootstrap_ci needs at least one value")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    theta = float(values.mean())
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, values.size, size=(n_resamples, values.size))].mean(axis=1)
    alpha = 1.0 - confidence
    q_low, q_high = np.quantile(means, [alpha / 2, 1 - alpha / 2])
    return theta, float(2 * theta - q_high), float(2 * theta - q_low)


def welch_t_test(a: Sequence[float], b: Sequence[float]) -> tuple[float, float]:
    """Welch's two-sample t-test (unequal variances): ``(t, p)``; NaN when a side has fewer than 2 values or
    both samples are constant."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.size < 2 or b.size < 2 or (np.ptp(a) == 0 and np.ptp(b) == 0):
        return float("nan"), float("nan")
    import warnings

    from scipy import stats  # a second and a half to import: only when a report compares

    with warnings.catch_warnings():  # a constant side (every seed at 0.24) is a valid sample, not a user's problem
        warnings.simplefilter("ignore", RuntimeWarning)
        result = stats.ttest_ind(a, b, equal_var=False)
    return float(result.statistic), float(result.pvalue)
