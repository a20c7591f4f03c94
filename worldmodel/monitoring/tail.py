"""Thresholds for rare alarms: the exponential tail of each statistic's hourly maxima, beyond what was counted.

Counting episodes (``episodes.calibrate_level``) sets the lowest thresholds at which the calibration runs hold no
more alarms than the target allows; at 1 a day on 200 hours that is 8 episodes. With d statistics, each under its
own threshold at one quantile level, it fails twice over where d nears that count:

* the level cannot go below every statistic's calibration maximum, and the maxima of d statistics are exceeded
  about d times in as many new hours (held out: ~1 a day for the monitor's 9 or 10 statistics, whatever the
  target; the level is *saturated*);
* the count is chosen on the runs it is counted on, so new runs exceed it more often than it allows.

Here the thresholds come from a model of the tail instead. The steps after each run's warm-up are cut into blocks
of about an hour (a run of up to 1.5 hours is one block); a statistic's block maxima above the (top + 1)-th highest
(u) are taken as exponential, P(M > t) = (top / n) exp(-(t - u) / beta): the tail of a CUSUM's (and an EWMA's) run
maxima is exponential in the threshold, its run length growing as exp(c h) (Siegmund 1985). beta is known only
from the ``top`` excesses (their mean b, 22 % standard error for 20), and a threshold set with b itself is passed
too often on average (exp is convex); averaged over what the excesses say of 1 / beta (a Gamma(top, top b)
posterior), the tail is a Pareto II, P(M > u + x) = (top / n) (1 + x / (top b))^-top. Each of the d statistics
gets one d-th of the budget (a union bound): its threshold is where a block exceeds it with probability
p = R x block hours / 24 / d,

    t = u + top b ((top / (n p))^(1 / top) - 1)     (the empirical (1 - p) quantile of the maxima where n p >= top)

The tail is an estimate, the calibration runs' own episodes a count: where those thresholds leave more episodes on
the calibration runs than the budget allows, p is shrunk (for all d alike) until they fit, so that a calibration
never holds more alarms than it was set for.

Where the budget allows many alarms per statistic (n p >= top, at 200 hours over ~2.5 a day for 9 statistics) or
there are too few blocks for a tail (under ``2 MIN_TOP``), the count decides as before: a block maximum cannot say
how many alarms an hour holds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from . import episodes as E

TOP_FRACTION = 0.1
"""The share of the block maxima, the highest, that the tail is fitted on."""
MIN_TOP = 5
"""Fewest maxima the tail is fitted on."""
SEARCH_STEPS = 16
"""Halvings (in log p) of the search for the p at which the calibration runs' own episodes fit the budget."""


def block_maxima(runs: Sequence[np.ndarray], warmup: int, block: int) -> np.ndarray:
    """(n,) the maximum of every block of about ``block`` steps of the runs [(T_i,)] after their warm-ups (a run's
    steps in round(len / block) equal blocks, at least one); blocks without a finite value are left out."""
    out = []
    for r in runs:
        x = np.asarray(r, np.float64)[warmup:]
        if not len(x):
            continue
        for part in np.array_split(x, max(1, round(len(x) / block))):
            ok = part[np.isfinite(part)]
            if len(ok):
                out.append(float(ok.max()))
    return np.asarray(out)


def tail_threshold(maxima: np.ndarray, p: float, top: int) -> float:
    """The level that a block maximum passes with probability p: from the exponential tail of the ``top``
    highest of ``maxima`` (n,), its scale's uncertainty averaged over (above), where n p < top; else their
    empirical (1 - p) quantile."""
    m = np.sort(np.asarray(maxima, np.float64))[::-1]
    n = len(m)
    if n * p >= top:
        return float(np.quantile(m, 1.0 - p))
    u = m[top]
    b = float(np.mean(m[:top] - u))
    return float(u + top * b * math.expm1(math.log(top / (n * p)) / top))


def calibrate_tail(stats: Sequence[Sequence[np.ndarray]], hours: float, per_day: float, warmup: int,
                   merge_gap: int, min_duration: int = 1) -> dict:
    """Thresholds for ``per_day`` episodes a day, as ``episodes.calibrate_level`` returns them (its arguments;
    "episodes", "per_day" and the rest are the calibration runs' own at these thresholds, never above the budget),
    with "method": "tail" where every statistic's threshold is its tail's (above; "tail_scale": the factor p was
    shrunk by, 1 where the runs fit at once), "count" where ``calibrate_level`` set them."""
    if hours <= 0:
        raise ValueError("calibration needs normal operation after the warm-up (0 hours)")
    steps = sum(max(0, len(r) - warmup) for r in stats[0])
    block = max(1, round(steps / hours))  # an hour of steps
    maxima = [block_maxima(s, warmup, block) for s in stats]
    n = min(len(m) for m in maxima)
    top = max(MIN_TOP, round(TOP_FRACTION * n))
    p = per_day * (hours / max(n, 1)) / 24.0 / len(stats)
    if n < 2 * MIN_TOP or n * p >= top:
        return {**E.calibrate_level(stats, hours, per_day, warmup, merge_gap, min_duration), "method": "count"}
    def count(thresholds: list[float]) -> int:
        return sum(len(E.episodes(E.flagged_any([s[i] for s in stats], thresholds, warmup), merge_gap,
                                  min_duration)) for i in range(len(stats[0])))

    allowed = per_day * hours / 24.0
    scale, thresholds = 1.0, [tail_threshold(m, p, top) for m in maxima]
    got = count(thresholds)
    if got > allowed:  # the tail promises fewer than the calibration runs hold: p shrunk until they fit
        lo, hi = 1e-6, 1.0
        for _ in range(SEARCH_STEPS):
            mid = math.sqrt(lo * hi)
            fits = count([tail_threshold(m, p * mid, top) for m in maxima]) <= allowed
            lo, hi = (mid, hi) if fits else (lo, mid)
        scale, thresholds = lo, [tail_threshold(m, p * lo, top) for m in maxima]
        got = count(thresholds)
    return {"thresholds": thresholds, **E.rate_summary(got, hours), "target_per_day": float(per_day),
            "enough": E.enough_data(got, hours, per_day), "method": "tail", "tail_scale": scale}
