"""Thresholds from the tail of hourly maxima (``monitoring.tail``), on Page's CUSUM of Gaussian noise: the
extrapolated threshold is passed as often as it promises on fresh runs, beyond what the calibration shows; with
nine statistics and a budget under the count's floor, the count saturates at about one alarm a day on new runs
while the tail keeps to the budget; a large budget is counted."""

import numpy as np

from worldmodel.monitoring import episodes as E
from worldmodel.monitoring import tail as Tl

STEPS, WARMUP, GAP = 630, 30, 10  # 600 steps after the warm-up: an hour at 6 s


def cusums(rng, runs: int, d: int, k: float = 0.5) -> np.ndarray:
    """(d, runs, STEPS) two-sided CUSUMs of unit Gaussian noise, 0 during the warm-up."""
    x = rng.standard_normal((STEPS, runs, d))
    up, down = np.zeros((runs, d)), np.zeros((runs, d))
    out = np.zeros((STEPS, runs, d))
    for t in range(WARMUP, STEPS):
        up = np.maximum(0.0, up + x[t] - k)
        down = np.maximum(0.0, down - x[t] - k)
        out[t] = np.maximum(up, down)
    return out.transpose(2, 1, 0)


def per_day(stats, thresholds) -> float:
    """Alarm episodes a day on runs stats (d, runs, STEPS) of an hour each."""
    count = 0
    for i in range(stats.shape[1]):
        flags = np.zeros(STEPS, bool)
        for s, t in zip(stats, thresholds):
            flags |= E.flagged(s[i], t, WARMUP)
        count += len(E.episodes(flags, GAP))
    return 24.0 * count / stats.shape[1]


def test_the_tail_threshold_holds_beyond_the_calibration_maximum():
    rng = np.random.default_rng(0)
    fresh = cusums(rng, 8000, 1)[0][:, WARMUP:].max(1)
    p = 1 / 400  # a quarter of what 100 runs can show
    shares = []
    for _ in range(10):  # ten calibrations of 100 hours each
        maxima = Tl.block_maxima(list(cusums(rng, 100, 1)[0]), WARMUP, 600)
        assert len(maxima) == 100
        shares.append(float(np.mean(fresh > Tl.tail_threshold(maxima, p, 10))))
    assert 0.5 * p < np.mean(shares) < 2.0 * p, np.array(shares) / p
    maxima = Tl.block_maxima(list(cusums(rng, 100, 1)[0]), WARMUP, 600)
    assert Tl.tail_threshold(maxima, 0.5, 10) == np.quantile(maxima, 0.5)  # a budget the maxima show


def test_nine_statistics_keep_to_a_budget_below_the_counts_floor():
    rng = np.random.default_rng(1)
    cal, fresh = cusums(rng, 400, 9), cusums(rng, 2400, 9)
    hours = 400.0
    tail = Tl.calibrate_tail([list(s) for s in cal], hours, 0.1, WARMUP, GAP)
    count = E.calibrate_level([list(s) for s in cal], hours, 0.1, WARMUP, GAP)
    assert tail["method"] == "tail"
    tail_rate, count_rate = per_day(fresh, tail["thresholds"]), per_day(fresh, count["thresholds"])
    assert tail_rate < 0.3, tail_rate  # the budget, 0.1, within the spread of 100 days
    assert count_rate > 0.2, count_rate  # 9 maxima of 400 runs: ~54 passes in 2400 new runs, 0.54 a day


def test_a_large_budget_is_counted():
    rng = np.random.default_rng(2)
    cal = cusums(rng, 60, 3)
    got = Tl.calibrate_tail([list(s) for s in cal], 60.0, 24.0, WARMUP, GAP)
    assert got["method"] == "count"
    assert got["thresholds"] == E.calibrate_level([list(s) for s in cal], 60.0, 24.0, WARMUP, GAP)["thresholds"]
    few = Tl.calibrate_tail([list(s[:8]) for s in cal], 8.0, 0.5, WARMUP, GAP)  # 8 blocks: too few for a tail
    assert few["method"] == "count"


def test_a_calibration_never_holds_more_alarms_than_its_budget():
    rng = np.random.default_rng(3)
    runs = []
    for _ in range(200):  # an hour's one event passes a level in 5 bursts: its maximum says it passes once
        x = np.zeros(STEPS)
        x[WARMUP + 100:WARMUP + 200:20] = rng.exponential(1.0)
        runs.append(x)
    got = Tl.calibrate_tail([runs], 200.0, 1.0, WARMUP, GAP)
    assert got["method"] == "tail" and got["tail_scale"] < 1.0
    assert got["episodes"] <= 1.0 * 200.0 / 24.0
    plain = Tl.tail_threshold(Tl.block_maxima(runs, WARMUP, 600), 1.0 * 1 / 24, 20)
    assert got["thresholds"][0] > plain  # raised above the tail's own
