"""Alarm thresholds: the (1 - rate) quantile of a statistic on normal runs.

A detector that flags a step where its statistic exceeds this threshold flags at most the share ``rate`` of the
normal runs' steps (the steps after each run's warm-up). Every per-sample threshold of the project is this one
function: the monitor's smoothed score and shift statistic (``score.fit_calibration``), the KL threshold stored with the
calibration
(``calibration.calibrate_model``), the classical detectors of ``detection`` and the KL line of a Rerun rollout
(``worldmodel.rerun.rollout.kl_threshold``). The monitor's default target, false alarms per day, sets its
thresholds from the tail of each statistic's hourly maxima, or by counting alarm episodes (``tail.calibrate_tail``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

METHODS = ("higher", "linear")
"""'higher': the smallest observed value with at most ``rate`` of the values above it (the monitor and the
detectors: a threshold that is one of the values, so the share flagged on the calibration runs is at most the
rate); 'linear': interpolated between the two values around the quantile (numpy's default, as np.percentile)."""


def threshold(runs: Sequence[np.ndarray], rate: float, warmup: int = 0, method: str = "higher") -> float:
    """The (1 - rate) quantile of a statistic over normal runs [(T_i,)]: each run's first ``warmup`` steps and its
    non-finite values (steps without the statistic) left out, the values pooled over the runs.

    rate: the target share of normal steps above the threshold, within [0, 1) (0: the largest value); method: see
    ``METHODS``. The values keep their dtype (a float32 statistic is interpolated in float32). Raises ValueError
    without finite values.
    """
    if not 0 <= rate < 1:
        raise ValueError(f"the rate must be within [0, 1), got {rate}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    x = np.concatenate([np.asarray(s)[warmup:] for s in runs])
    x = x[np.isfinite(x)]
    if not len(x):
        raise ValueError("no finite values of the statistic on the normal runs")
    return float(np.quantile(x, 1 - rate, method=method))
