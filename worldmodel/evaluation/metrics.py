"""Scores of open-loop predictions: normalised MSE per horizon and dimension, spreads across runs, the Lab horizon,
and the calibration of a predictive distribution given by K samples (interval coverage, CRPS).

Shapes: K samples, N windows, H horizon steps (index h - 1 for horizon h), O observation dimensions, R runs.
Everything is in normalised units: an error is divided by the training split's standard deviation of its
dimension, so a normalised MSE of 1.0 is "no better than predicting the training mean" and dimensions of
different physical units can be averaged. All functions are plain numpy (float64 results).
"""

from __future__ import annotations

import numpy as np

from worldmodel.data.readings import coords

LAB_THRESHOLD = 0.1
"""The seed chapter's Lab criterion: a prediction stops being useful where its mean normalised MSE exceeds 0.1."""

QUANTILES = {"q05": 0.05, "q25": 0.25, "median": 0.5, "q75": 0.75, "q95": 0.95}
"""Quantiles of per-run values that :func:`spread` reports."""


def squared_error(pred: np.ndarray, truth: np.ndarray, std: np.ndarray) -> np.ndarray:
    """((pred - truth) / std)^2: pred and truth (N, H, O) physical units, std (O,) -> (N, H, O) normalised."""
    return ((np.asarray(pred, np.float64) - truth) / np.asarray(std, np.float64)) ** 2


def per_run(values: np.ndarray, runs: np.ndarray) -> np.ndarray:
    """Mean of the windows of each run: values (N, ...), runs (N,) run ids -> (R, ...) in order of first appearance.

    Runs with more windows then weigh the same as runs with fewer: the spread across runs is one number per run.
    """
    runs = np.asarray(runs)
    _, first = np.unique(runs, return_index=True)
    order = runs[np.sort(first)]
    return np.stack([values[runs == r].mean(0) for r in order])


def spread(per_run_values: np.ndarray) -> dict[str, np.ndarray]:
    """Mean, sample standard deviation (ddof 1; 0 for a single run) and quantiles across runs (axis 0).

    per_run_values (R, ...) -> dict of arrays (...).
    """
    x = np.asarray(per_run_values, np.float64)
    out = {"mean": x.mean(0), "std": x.std(0, ddof=1) if len(x) > 1 else np.zeros(x.shape[1:])}
    for name, q in QUANTILES.items():
        out[name] = np.quantile(x, q, axis=0)
    return out


def lab_horizon(curve: np.ndarray, threshold: float = LAB_THRESHOLD) -> int | None:
    """The first horizon h (1-based) at which ``curve`` (H,) exceeds ``threshold``; None if it never does.

    A NaN counts as exceeding (a diverged prediction is not useful).
    """
    above = ~(np.asarray(curve, np.float64) <= threshold)
    return int(np.argmax(above)) + 1 if above.any() else None


def coverage(samples: np.ndarray, truth: np.ndarray, level: float) -> np.ndarray:
    """How much the truth lies in the central ``level`` interval of the distribution the samples come from:
    samples (K, N, H, O), truth (N, H, O) -> (N, H, O) in [0, 1], whose mean a calibrated model brings to
    ``level`` at any K.

    From the truth's rank among the K samples (r below it, t equal to it): under calibration its probability
    integral transform is uniform on [r / (K + 1), (r + t + 1) / (K + 1)], and the value is the share of that
    span inside [(1 - level) / 2, (1 + level) / 2]. (The interval between sample quantiles would be too narrow
    with few samples: a calibrated model's 90 % interval from 16 samples spans order statistics 1.75 to 15.25 and
    covers 13.5 / 17 = 79 % on average, not 90 %.)
    """
    if not 0 < level < 1:
        raise ValueError(f"coverage level must be within (0, 1), got {level}")
    samples, truth = np.asarray(samples, np.float64), np.asarray(truth, np.float64)
    K = samples.shape[0]
    below, ties = (samples < truth).sum(0), (samples == truth).sum(0)
    lo, hi = below / (K + 1), (below + ties + 1) / (K + 1)
    inside = np.minimum(hi, (1 + level) / 2) - np.maximum(lo, (1 - level) / 2)
    out = np.clip(inside, 0.0, None) / (hi - lo)
    return np.where(np.isfinite(truth) & np.isfinite(samples).all(0), out, 0.0)


def crps(samples: np.ndarray, truth: np.ndarray, fair: bool = True) -> np.ndarray:
    """Continuous ranked probability score of the sample distribution: E|X - y| - 0.5 E|X - X'| per dimension.

    samples (K, N, H, O), truth (N, H, O) -> (N, H, O), in the units of its inputs (normalise both first).
    ``fair`` (default): E|X - X'| over the K (K - 1) pairs of distinct samples, an unbiased estimate of the CRPS
    of the distribution the samples come from; otherwise over all K^2 pairs, the CRPS of the empirical
    distribution of the samples itself. For one sample both are |X - y|. Lower is better; for a point
    prediction it is the absolute error.

    E|X - X'| uses the sorted samples: sum_{i,j} |x_i - x_j| = 2 sum_i (2 i - K - 1) x_(i), i = 1..K.
    """
    x = np.asarray(samples, np.float64)
    K = x.shape[0]
    to_truth = np.abs(x - truth).mean(0)
    if K == 1:
        return to_truth
    ranks = (2 * np.arange(1, K + 1) - K - 1).reshape((K,) + (1,) * (x.ndim - 1))
    pair_sum = 2 * (np.sort(x, axis=0) * ranks).sum(0)
    pairs = K * (K - 1) if fair else K * K
    return to_truth - 0.5 * pair_sum / pairs


def reading_coverage(samples: np.ndarray, truth: np.ndarray, readings: list, obs_std: np.ndarray,
                     level: float) -> np.ndarray:
    """Share of each reading's coordinates (:mod:`worldmodel.data.readings`) inside the central ``level`` interval
    of the samples (:func:`coverage`): samples (K, N, H, O), truth (N, H, O) physical -> (N, H, R), a vector
    field's the variance-weighted share over its components."""
    out = []
    for r in readings:
        c = coverage(coords(samples, r, obs_std), coords(truth, r, obs_std), level)
        out.append(c[..., 0] if r.basis is None else (c * r.variance).sum(-1) / r.variance.sum())
    return np.stack(out, -1)
