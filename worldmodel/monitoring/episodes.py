"""Alarm episodes, what an operator sees as one alarm, and their rate per day of normal operation.

Definition (the same for calibration, ``worldmodel monitor``'s alarms and the detection figures of merit):

* a step t is *flagged* where the reported score (after the smoothing) is above the threshold, t is past the
  run's warm-up and the score is finite;
* flagged steps with at most ``merge_gap`` unflagged steps between them form one *stretch*, from its first
  flagged step to its last;
* a stretch that spans at least ``min_duration`` steps (last - first + 1) is an *alarm episode*. It starts at its
  first flagged step and is *raised* (shown to the operator) ``min_duration - 1`` steps later.

A run's normal operation is the time from its first step after the warm-up to the end of its last sample, on the
recording's clock (``log_time`` stamps and the sample period: hours, not samples). The rate of false alarms is
episodes per hour of that (x 24: per day), with an exact (Garwood) Poisson confidence interval.

Calibration (``calibrate_level``) chooses the lowest threshold above which the episodes on the calibration runs
never exceed the target rate: the episode count as a function of the threshold is computed for every candidate
threshold (every value of the statistic) in one pass, adding the steps from the highest value down and joining
their stretches (a union-find), so 200 hours of steps cost a fraction of a second.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq
from scipy.stats import chi2, nbinom

LEVEL = 0.95
"""Confidence level of the rate's interval."""
ENOUGH = 2.0
"""A calibration is enough where the upper bound of its achieved rate is at most ENOUGH x the target."""


def stretches(flags: np.ndarray, merge_gap: int) -> tuple[np.ndarray, np.ndarray]:
    """(starts, ends) (inclusive) of the stretches of flagged steps, gaps of up to ``merge_gap`` steps joined."""
    on = np.flatnonzero(np.asarray(flags, bool))
    if not len(on):
        return np.zeros(0, int), np.zeros(0, int)
    breaks = np.flatnonzero(np.diff(on) > merge_gap + 1)
    return np.r_[on[0], on[breaks + 1]], np.r_[on[breaks], on[-1]]


def episodes(flags: np.ndarray, merge_gap: int, min_duration: int = 1) -> list[tuple[int, int]]:
    """The alarm episodes (start, end) (inclusive steps) of one run's flags (T,)."""
    a, b = stretches(flags, merge_gap)
    keep = b - a + 1 >= min_duration
    return list(zip(a[keep].tolist(), b[keep].tolist()))


def flagged(stat: np.ndarray, threshold: float, warmup: int) -> np.ndarray:
    """(T,) bool: statistic above the threshold, never within the warm-up, never where it is not finite."""
    s = np.asarray(stat, np.float64)
    out = np.isfinite(s) & (s > threshold)
    out[:warmup] = False
    return out


def flagged_any(stats: Sequence[np.ndarray], thresholds: Sequence[float], warmup: int) -> np.ndarray:
    """(T,) bool: any of one run's statistics [(T,)] over its own threshold (``flagged``)."""
    out = flagged(stats[0], thresholds[0], warmup)
    for s, t in zip(stats[1:], thresholds[1:]):
        out |= flagged(s, t, warmup)
    return out


def operation_hours(steps: int, sample_period_s: float, warmup: int = 0, t_ns=None) -> float:
    """Hours of normal operation a run of ``steps`` samples holds after its warm-up: from the stamp of its first
    step after the warm-up to its last stamp plus one sample period (``t_ns`` (T,) int64; without it, steps on the
    sample grid)."""
    if steps <= warmup:
        return 0.0
    if t_ns is not None and len(t_ns) == steps:
        return float((int(t_ns[-1]) - int(t_ns[warmup])) / 1e9 + sample_period_s) / 3600.0
    return (steps - warmup) * float(sample_period_s) / 3600.0


def poisson_interval(count: int, exposure: float, level: float = LEVEL) -> tuple[float, float]:
    """Exact (Garwood) two-sided interval of a Poisson rate: ``count`` events in ``exposure`` (hours, say)."""
    if exposure <= 0:
        return 0.0, math.inf
    a = 1 - level
    lo = 0.0 if count == 0 else chi2.ppf(a / 2, 2 * count) / 2
    hi = chi2.ppf(1 - a / 2, 2 * count + 2) / 2
    return float(lo / exposure), float(hi / exposure)


def rate_summary(count: int, hours: float, level: float = LEVEL) -> dict:
    """{"episodes", "hours", "per_day", "per_day_ci" [lo, hi]} of ``count`` episodes in ``hours`` hours."""
    lo, hi = poisson_interval(count, hours, level)
    return {"episodes": int(count), "hours": float(hours),
            "per_day": None if hours <= 0 else 24.0 * count / hours, "per_day_ci": [24.0 * lo, 24.0 * hi]}


class MarginError(ValueError):
    """No calibration rate gives the held-out confidence asked for."""


def margin_rate(per_day: float, confidence: float, hours: float, held_out_hours: float) -> float:
    """The rate R' (per day) to calibrate at so that, on ``held_out_hours`` of new normal operation, the alarm
    episodes stay at most ``per_day`` a day with probability ``confidence``, for a threshold calibrated on ``hours``.

    Two spreads add up: the threshold's true rate is known only from the episodes counted on the calibration runs
    (about R' hours / 24 of them: its posterior is Gamma(R' hours / 24 + 1/2, hours / 24), Jeffreys' prior), and the
    held-out count is Poisson at that rate. Together the count N is negative binomial, and R' solves
    P(N <= floor(per_day x held_out_hours / 24)) = confidence. On 200 h each at 1 a day: 0.64 for 0.8, 0.48 for
    0.9. MarginError where no rate gives that confidence (too few calibration hours to pin the rate down, or too
    few held-out hours for the target to allow one episode)."""
    if not 0 < confidence < 1:
        raise ValueError(f"the held-out confidence must be within (0, 1), got {confidence}")
    if not (hours > 0 and held_out_hours > 0):
        raise ValueError("the margin needs hours of calibration and of held-out operation")
    allowed = math.floor(per_day * held_out_hours / 24.0 + 1e-9)
    share = hours / (hours + held_out_hours)

    def p(rate: float) -> float:
        return float(nbinom.cdf(allowed, rate * hours / 24.0 + 0.5, share)) - confidence

    if p(per_day) >= 0:
        return float(per_day)
    if p(1e-9 * per_day) < 0:
        raise MarginError(f"no threshold calibrated on {hours:.3g} h keeps {held_out_hours:.4g} new hours within "
                          f"{per_day:g} false alarm(s) a day with probability {confidence:g} (the target allows "
                          f"{allowed} episode(s) there): calibrate on more hours (--calibration-hours), or ask for a "
                          f"lower --held-out-confidence")
    return float(brentq(p, 1e-9 * per_day, per_day, xtol=1e-6 * per_day))


@dataclass(frozen=True)
class FalseAlarms(Mapping):
    """What a monitor's threshold rests on: ``episodes`` alarm episodes on the calibration runs in ``hours`` hours of
    their normal operation, the achieved rate ``per_day`` with its 95 % (Garwood) interval ``per_day_ci``, the
    ``target_per_day`` (None for a per-sample target) and whether the interval's upper bound is at most twice the
    target (``enough``; None without a target); with a margin (``margin_rate``), the lower rate
    ``calibrated_per_day`` that the threshold was set to, so that ``held_out_hours`` of new normal operation stay
    at most the target with probability ``confidence``. Read by attribute; it is also the read-only mapping of its
    JSON form (``to_dict``: the same keys, in this order)."""

    episodes: int
    hours: float
    per_day: float | None
    per_day_ci: tuple[float, float]
    target_per_day: float | None = None
    enough: bool | None = None
    calibrated_per_day: float | None = None
    confidence: float | None = None
    held_out_hours: float | None = None

    @classmethod
    def of(cls, count: int, hours: float, target_per_day: float | None, level: float = LEVEL,
           margin: tuple[float, float, float] | None = None) -> "FalseAlarms":
        """``count`` episodes in ``hours`` hours against ``target_per_day`` (``rate_summary``, ``enough_data``);
        margin: (the rate calibrated at, the confidence, the held-out hours), or None (calibrated at the target)."""
        r = rate_summary(count, hours, level)
        rate, confidence, held = (target_per_day, None, None) if margin is None else margin
        return cls(r["episodes"], r["hours"], r["per_day"], tuple(r["per_day_ci"]), target_per_day,
                   None if target_per_day is None else enough_data(count, hours, target_per_day, level),
                   rate, confidence, held)

    def to_dict(self) -> dict:
        return {"episodes": self.episodes, "hours": self.hours, "per_day": self.per_day,
                "per_day_ci": list(self.per_day_ci), "target_per_day": self.target_per_day, "enough": self.enough,
                "calibrated_per_day": self.calibrated_per_day, "confidence": self.confidence,
                "held_out_hours": self.held_out_hours}

    @classmethod
    def from_dict(cls, d: dict | None) -> "FalseAlarms | None":
        """Inverse of ``to_dict``; None for an empty entry (a calibration made without the runs' clock)."""
        if not d:
            return None
        return cls(int(d["episodes"]), float(d["hours"]), None if d["per_day"] is None else float(d["per_day"]),
                   tuple(float(v) for v in d["per_day_ci"]), d.get("target_per_day"), d.get("enough"),
                   d.get("calibrated_per_day", d.get("target_per_day")), d.get("confidence"),
                   d.get("held_out_hours"))

    def __getitem__(self, key: str):
        return self.to_dict()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.to_dict())

    def __len__(self) -> int:
        return len(self.to_dict())


def hours_needed(per_day: float, level: float = LEVEL, enough: float = ENOUGH) -> float:
    """The least hours of normal operation at which a threshold set to ``per_day`` episodes a day is enough
    (``enough_data``): where even the most episodes it may rest on (the target's share of those hours) give an
    upper bound of at most ``enough`` x the target."""
    k = 0
    while poisson_interval(k, 1.0, level)[1] > enough * max(k, 1e-12):
        k += 1
    hours = 24.0 * k / per_day
    while not enough_data(math.floor(per_day * hours / 24.0 + 1e-9), hours, per_day, level, enough):
        hours *= 1.01
    return hours


def enough_data(count: int, hours: float, per_day: float, level: float = LEVEL, enough: float = ENOUGH) -> bool:
    """Whether ``count`` episodes in ``hours`` pin the rate down: its upper bound at most ``enough`` x per_day."""
    return 24.0 * poisson_interval(count, hours, level)[1] <= enough * per_day


def _rank_statistic(stats: Sequence[Sequence[np.ndarray]], warmup: int):
    """Per run, the integer rank statistic r_t = max over statistics of the number of counted calibration
    values of that statistic at or below its value at t (0 where none is counted: warm-up, not finite), and per
    statistic its sorted counted values. A step is above every statistic's threshold at level L exactly where
    r_t > L."""
    sorted_vals = []
    for runs in stats:
        vals = np.concatenate([np.asarray(s, np.float64)[warmup:] for s in runs]) if runs else np.zeros(0)
        sorted_vals.append(np.sort(vals[np.isfinite(vals)]))
    out = []
    for i in range(len(stats[0])):
        r = np.zeros(len(stats[0][i]), np.int64)
        for runs, sv in zip(stats, sorted_vals):
            s = np.asarray(runs[i], np.float64)
            ok = np.isfinite(s)
            ok[:warmup] = False
            r = np.maximum(r, np.where(ok, np.searchsorted(sv, np.where(ok, s, 0.0), side="right"), 0))
        out.append(r)
    return out, sorted_vals


def count_curve(runs: Sequence[np.ndarray], merge_gap: int, min_duration: int = 1, stop_above: float = math.inf):
    """The episodes of runs [(T_i,)] of a statistic, as a function of the threshold: (values, counts), values the
    distinct finite values in decreasing order and counts[j] the episodes where the steps above values[j] are
    flagged (counts[0] = 0). NaN steps are never flagged (set them NaN for the warm-up). Stops after the first
    count above ``stop_above``."""
    lens = [len(r) for r in runs]
    offsets = np.cumsum([0] + [n + merge_gap + 2 for n in lens])[:-1]  # runs never join
    x = np.concatenate([np.asarray(r, np.float64) for r in runs]) if runs else np.zeros(0)
    pos = np.concatenate([o + np.arange(n) for o, n in zip(offsets, lens)]) if runs else np.zeros(0, int)
    ok = np.isfinite(x)
    x, pos = x[ok], pos[ok]
    order = np.argsort(-x, kind="stable")
    x, pos = x[order], pos[order]
    size = int(offsets[-1] + lens[-1] + merge_gap + 2) if runs else 0
    parent = np.full(size, -1, np.int64)  # -1: not flagged; else union-find parent
    lo, hi = {}, {}  # root -> first, last flagged position of its stretch
    on = np.zeros(size, bool)
    values, counts, count = [], [0], 0
    reach = merge_gap + 1

    def find(p: int) -> int:
        root = p
        while parent[root] != root:
            root = parent[root]
        while parent[p] != root:
            parent[p], p = root, parent[p]
        return root

    long = lambda r: hi[r] - lo[r] + 1 >= min_duration  # noqa: E731
    n, i = len(x), 0
    while i < n:
        v = x[i]
        values.append(float(v))
        j = i
        while j < n and x[j] == v:
            j += 1
        if counts[-1] > stop_above:
            break
        for p in pos[i:j].tolist():
            parent[p], lo[p], hi[p] = p, p, p
            on[p] = True
            count += long(p)
            left = np.flatnonzero(on[max(0, p - reach):p])
            right = np.flatnonzero(on[p + 1:p + 1 + reach])
            for q in ([max(0, p - reach) + int(left[-1])] if len(left) else []) + \
                     ([p + 1 + int(right[0])] if len(right) else []):
                a, b = find(p), find(q)
                if a == b:
                    continue
                count -= long(a) + long(b)
                parent[b] = a
                lo[a], hi[a] = min(lo[a], lo[b]), max(hi[a], hi[b])
                count += long(a)
        counts.append(count)
        i = j
    return np.asarray(values), np.asarray(counts[:len(values)])


def calibrate_level(stats: Sequence[Sequence[np.ndarray]], hours: float, per_day: float, warmup: int,
                    merge_gap: int, min_duration: int = 1) -> dict:
    """Thresholds for target ``per_day`` episodes a day of normal operation on calibration runs of ``hours``.

    stats: per statistic (the monitor's smoothed score, its shift statistic), per run its values (T_i,); a step
    is flagged where any statistic is above its threshold. Every statistic's threshold is at the same quantile
    level of its calibration values (as the per-sample calibration), and the level is the lowest at which the
    episodes, for that level and every higher one, are at most per_day x hours / 24. Returns {"thresholds" [one
    per statistic, each one of its values, or -inf where all are flagged], "episodes", "hours", "per_day",
    "per_day_ci", "target_per_day", "enough"}.
    """
    if hours <= 0:
        raise ValueError("calibration needs normal operation after the warm-up (0 hours)")
    ranks, sorted_vals = _rank_statistic(stats, warmup)
    allowed = per_day * hours / 24.0
    levels, counts = count_curve([np.where(r > 0, r, np.nan).astype(np.float64) for r in ranks], merge_gap,
                                 min_duration, stop_above=allowed)
    if not len(levels):
        raise ValueError("no finite values of the statistic on the calibration runs")
    over = np.flatnonzero(counts > allowed)
    j = (over[0] - 1) if len(over) else len(levels) - 1  # the last level before the count first exceeds it
    level = int(levels[j])
    thresholds = []
    for sv in sorted_vals:  # the largest value of each statistic with at most ``level`` values at or below it
        k = np.searchsorted(sv, sv, side="right")
        below = sv[k <= level]
        thresholds.append(float(below[-1]) if len(below) else -math.inf)
    count = int(counts[j])
    return {"thresholds": thresholds, **rate_summary(count, hours), "target_per_day": float(per_day),
            "enough": enough_data(count, hours, per_day)}
