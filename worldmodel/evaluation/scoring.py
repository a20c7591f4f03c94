"""The report entry of one predictor: its point prediction's normalised MSE per horizon (spread across runs, per
reading, channel and dimension, the Lab horizon) and, for K >= 2 samples, their calibration (coverage, CRPS,
sharpness). The headline ``nmse`` is the mean over readings, each weighted alike (:mod:`.readings`); ``nmse_dims``
the mean over observation dimensions, which a wide field such as a spectrum dominates.
The fields are listed under ``models`` in :mod:`worldmodel.evaluation.evaluate`'s description of metrics.json.
"""

from __future__ import annotations

import numpy as np

from worldmodel.data import readings as readings_mod

from . import metrics


def json_numbers(x) -> list | float | None:
    """numpy -> JSON lists, non-finite values as None."""
    a = np.asarray(x, np.float64)
    if a.ndim == 0:
        return float(a) if np.isfinite(a) else None
    return [json_numbers(v) for v in a]


def json_spread(per_run_values: np.ndarray) -> dict:
    """:func:`metrics.spread` across runs (axis 0) of (R, ...) values, as JSON numbers."""
    return {k: json_numbers(v) for k, v in metrics.spread(per_run_values).items()}


def score(point: np.ndarray, samples: np.ndarray | None, truth: np.ndarray, std: np.ndarray, runs: np.ndarray,
          channels: dict[str, list[int]], threshold: float, readings: list, latent: np.ndarray | None = None,
          noise: np.ndarray | None = None) -> dict:
    """The report entry of one predictor: point (N, H, O), samples (K, N, H, O) or None, truth (N, H, O) physical
    units, std (O,) normalisation, runs (N,) run id of every window, channels {topic: [lo, hi)}, readings
    (:func:`.readings.fit`); latent (K, N, H, O): a world model's samples before the observation noise (O,) was
    added to make ``samples``."""
    with np.errstate(over="ignore", invalid="ignore"):  # a diverging baseline scores inf / NaN, written as null
        return _score(point, samples, truth, std, runs, channels, threshold, readings, latent, noise)


def _score(point, samples, truth, std, runs, channels, threshold, readings, latent=None, noise=None) -> dict:
    sq = metrics.squared_error(point, truth, std)  # (N, H, O)
    by_run = metrics.per_run(sq, runs)  # (R, H, O)
    dims = by_run.mean(-1)  # (R, H)
    by_reading = metrics.per_run(readings_mod.squared_error(point, truth, readings, std), runs)  # (R, H, Rd)
    overall = by_reading.mean(-1)  # (R, H): every reading alike
    entry = {"nmse": {**json_spread(overall), "per_run": json_numbers(overall)},
             "nmse_dims": {**json_spread(dims), "per_run": json_numbers(dims)}}
    entry["lab_horizon"] = metrics.lab_horizon(overall.mean(0), threshold)
    entry["readings"] = {}
    for j, r in enumerate(readings):
        ch = by_reading[..., j]
        entry["readings"][r.name] = {"nmse": json_spread(ch), "lab_horizon": metrics.lab_horizon(ch.mean(0), threshold),
                                     "nmse_columns": json_numbers(by_run[..., r.columns].mean((0, 2)))}
    entry["channels"] = {}
    for topic, (lo, hi) in channels.items():
        ch = by_run[..., lo:hi].mean(-1)
        entry["channels"][topic] = {"nmse": json_spread(ch), "lab_horizon": metrics.lab_horizon(ch.mean(0), threshold)}
    entry["dimensions"] = {"nmse_mean": json_numbers(by_run.mean(0))}
    entry["samples"] = None
    if samples is not None and samples.shape[0] >= 2:
        own = samples if latent is None else latent
        mean_sq = metrics.per_run(readings_mod.squared_error(own.mean(0), truth, readings, std), runs).mean(-1)
        cov50 = metrics.per_run(metrics.coverage(samples, truth, 0.5), runs)
        cov90 = metrics.per_run(metrics.coverage(samples, truth, 0.9), runs)
        crps = metrics.per_run(metrics.crps(samples / std, truth / std), runs)  # CRPS scales with the units
        sharpness = metrics.per_run(samples.std(0) / std, runs).mean(-1)
        latent_sharpness = metrics.per_run(own.std(0) / std, runs).mean(-1)  # 0 for a deterministic model
        entry["samples"] = {
            "nmse_of_mean": json_spread(mean_sq), "coverage_50": json_spread(cov50.mean(-1)),
            "coverage_90": json_spread(cov90.mean(-1)), "crps": json_spread(crps.mean(-1)), "sharpness": json_spread(sharpness),
            "latent_sharpness": json_spread(latent_sharpness),
            "observation_noise": None if noise is None else json_numbers(noise / std),
            "overall": {"coverage_50": json_numbers(cov50.mean()), "coverage_90": json_numbers(cov90.mean()),
                        "crps": json_numbers(crps.mean())},
            "channels": {t: {"crps": json_numbers(crps[..., lo:hi].mean((0, 2))),
                             "coverage_90": json_numbers(cov90[..., lo:hi].mean((0, 2)))}
                         for t, (lo, hi) in channels.items()}}
        rcov = {level: metrics.per_run(metrics.reading_coverage(samples, truth, readings, std, level / 100), runs)
                for level in (50, 90)}  # (R, H, Rd)
        entry["samples"]["readings"] = {r.name: {f"coverage_{level}": json_numbers(c[..., j].mean(0))
                                                 for level, c in rcov.items()} for j, r in enumerate(readings)}
    return entry
