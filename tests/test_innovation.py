"""The innovation CUSUM (``worldmodel.monitoring.innovation``): Page's two-sided test per feature, fitted on normal
runs, exact across chunks, quick on a mean shift and slow to alarm on noise."""

import numpy as np
import pytest

from worldmodel.monitoring import innovation as I
from worldmodel.monitoring.threshold import threshold

FIELDS = [("/s/T_K", slice(0, 1)), ("/s/P_kPa", slice(1, 2)), ("/s/spectrum", slice(2, 14))]


def _runs(rng, n=6, T=400, O=14):
    return [rng.normal(size=(T, O)) for _ in range(n)]


def test_fit_standardises_every_feature_on_normal_runs():
    rng = np.random.default_rng(0)
    runs = [3.0 + 2.0 * r for r in _runs(rng)]  # innovations off centre and too wide: fit must undo both
    m = I.fit(runs, FIELDS, warmup=10)
    assert m.basis.shape == (14, 1 + 1 + 2) and list(m.feature_field) == [0, 1, 2, 2]
    x = np.concatenate([m.features(r[10:]) for r in runs])
    assert np.all(np.abs(np.median(x, 0)) < 0.05) and np.allclose(np.std(x, 0), 1.0, atol=0.08)
    back = I.CusumModel.from_dict(m.to_dict())
    assert np.array_equal(back.features(runs[0]), m.features(runs[0])) and back.k == m.k


def test_chunks_give_the_one_pass_statistic_and_the_warmup_is_never_counted():
    rng = np.random.default_rng(1)
    m = I.fit(_runs(rng), FIELDS, warmup=5)
    nu = rng.normal(size=(300, 14)) + 0.3
    whole = I.statistic(m, nu, warmup=20)
    tr = I.CusumTracker(m, 20)
    parts = np.concatenate([tr.update(nu[a:b]) for a, b in [(0, 7), (7, 8), (8, 150), (150, 300)]])
    assert np.array_equal(parts, whole) and np.all(whole[:20] == 0) and whole[20:].max() > 0


def test_a_one_sigma_shift_in_one_reading_is_found_quickly_and_named():
    """Page's CUSUM with k = 0.5 at a threshold its normal runs pass at 1 step in 10,000: a 1-sigma offset of the
    pressure alone is flagged within ~20 steps (the ARL of such a test is about 10 steps for a 1-sigma shift at
    h = 5-6), where a threshold on the innovation itself, at the same rate, waits on average ~100 steps."""
    rng = np.random.default_rng(2)
    normal = _runs(rng, n=20, T=500)
    m = I.fit(normal, FIELDS, warmup=10)
    h = threshold([I.statistic(m, r, 10) for r in normal], 1e-4, 10)
    raw_h = threshold([np.abs(m.features(r)).max(1) for r in normal], 1e-4, 10)
    delays, raw_delays, early = [], [], 0
    for _ in range(20):
        nu = rng.normal(size=(400, 14))
        nu[100:, 1] += 1.0
        c = I.statistic(m, nu, 10)
        early += bool((c[10:100] > h).any())
        first = np.flatnonzero(c[100:] > h)
        delays.append(first[0] if len(first) else 300)
        raw = np.flatnonzero(np.abs(m.features(nu[100:])).max(1) > raw_h)
        raw_delays.append(raw[0] if len(raw) else 300)
        states = I.CusumTracker(m, 10).states(nu)
        assert m.field_scores(states, 3)[-1].argmax() == 1  # the pressure holds the statistic
    assert early <= 2  # 20 x 90 normal steps at 1 in 10,000: a false alarm before onset is rare
    assert np.median(delays) <= 20 and np.median(raw_delays) > 3 * np.median(delays), (delays, raw_delays)


def test_noise_alone_keeps_the_cusum_low_and_missing_readings_count_as_no_evidence():
    rng = np.random.default_rng(3)
    m = I.fit(_runs(rng), FIELDS)
    nu = rng.normal(size=(2000, 14))
    c = I.statistic(m, nu, 0)
    assert np.median(c) < 2.5  # max over 4 two-sided CUSUMs of unit noise at k = 0.5 hovers near 1
    gap = nu.copy()
    gap[500:, 1] = np.nan  # the pressure stops: its CUSUM decays to zero instead of alarming
    states = I.CusumTracker(m, 0).states(gap)
    assert np.all(states[600:, 1] <= states[500, 1] + 1e-12) and states[-1, 1] == 0


def test_normalised_divides_by_the_forecast_spread_and_floor():
    resid = np.array([[0.3, -0.8]])
    spread = np.array([[0.05, 0.12]])
    floor = np.array([0.2, 0.1])
    nu = I.normalised(resid, spread, floor)
    assert nu == pytest.approx(resid / np.sqrt(spread + floor ** 2))
    assert I.normalised(resid, None, 0.5) == pytest.approx(resid / 0.5)
