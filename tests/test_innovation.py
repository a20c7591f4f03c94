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


def test_the_monitor_innovation_term_is_calibrated_with_the_others_and_names_the_reading():
    """Synthetic traces whose one-step residuals are the forecast's spread of noise; a fault offsets the second
    reading by 0.8 of it from step 300. With the 'innovation' term, alone or beside the others, the monitor flags it
    within a few dozen steps and names that reading. Every combination of terms keeps the calibration runs' flagged
    share at the target, and per day the episodes."""
    import json

    from worldmodel.monitoring import attribution as A, filter as M, score as MS

    rng = np.random.default_rng(4)
    cols = [("/a", "x", 1), ("/a", "y", 1), ("/b", "spectrum", 12)]
    fields = M.fields_of(cols)

    def trace(offset_from=None):
        resid = rng.normal(0, 0.3, (600, 14))
        if offset_from is not None:
            resid[offset_from:, 1] += 0.8 * 0.3
        return M.Trace(rng.gamma(2.0, 1.0, 600), resid, np.full((600, 14), 0.01), np.zeros((600, 14)),
                       np.zeros((600, 1)), resid.copy())

    normal = [trace() for _ in range(8)]
    faulty = [trace(offset_from=300) for _ in range(6)]
    delays = {}
    for terms in (("innovation",), ("kl", "nll", "shift"), ("kl", "nll", "shift", "innovation")):
        cfg = M.MonitorConfig(warmup=10, false_alarm_rate=0.01, terms=terms)
        cal = MS.fit_calibration(normal, cols, cfg)
        assert (cal.cusum is not None) == ("innovation" in terms)
        flagged = np.concatenate([MS.score_run(t, cal, fields)["smoothed"][10:] > cal.threshold for t in normal])
        assert cal.achieved_rate == pytest.approx(flagged.mean()) and 0.007 <= cal.achieved_rate <= 0.01
        first = []
        for t in faulty:
            on = np.flatnonzero(MS.score_run(t, cal, fields)["smoothed"][300:] > cal.threshold)
            first.append(on[0] if len(on) else 300)
        delays[terms] = np.median(first)
        if "innovation" in terms:
            back = MS.Calibration.from_dict(json.loads(json.dumps(cal.to_dict())))
            assert back.cusum_threshold == cal.cusum_threshold and back.cusum_gain == cal.cusum_gain
            np.testing.assert_array_equal(MS.score_run(faulty[0], back, fields)["smoothed"],
                                          MS.score_run(faulty[0], cal, fields)["smoothed"])
            scored = MS.score_run(faulty[0], cal, fields)
            found = A.alarms(scored["smoothed"] > cal.threshold, scored["smoothed"], scored["z"],
                             [n for n, _ in fields], np.arange(600) * 0.1, merge_gap=20,
                             cusum_ratio=scored["cusum_z"] / cal.cusum_threshold)
            late = [a for a in found if a["start_step"] >= 300]
            assert late and late[0]["channels"][0] == "/a/y" and late[0]["cusum_contributions"]["/a/y"] >= 1, late
    # on white residuals the shift term's running mean is as quick (both are mean-shift tests): no term is lost
    assert all(d <= 40 for d in delays.values()), delays
    hours = [600 * 6 / 3600] * len(normal)  # 6 s a step
    cfg = M.MonitorConfig(warmup=10, false_alarms_per_day=24.0, terms=("kl", "nll", "shift", "innovation"))
    cal = MS.fit_calibration(normal, cols, cfg, hours=hours)
    assert cal.false_alarms.episodes <= 24.0 * sum(hours) / 24 and np.isfinite(cal.cusum_threshold)


def test_winsorised_features_bound_what_one_transient_adds():
    rng = np.random.default_rng(5)
    runs = _runs(rng, n=4, T=300)
    plain, robust = I.fit(runs, FIELDS, warmup=5), I.fit(runs, FIELDS, warmup=5, clip=4.0)
    nu = rng.normal(size=(100, 14))
    nu[50, 0] = 80.0  # one step's huge innovation in the first reading
    assert I.statistic(plain, nu, 5)[50] > 60 and I.statistic(robust, nu, 5)[50] <= 4.0 - 0.5 + 10
    assert np.abs(robust.features(nu)).max() == 4.0
    back = I.CusumModel.from_dict(robust.to_dict())
    assert back.clip == 4.0 and I.CusumModel.from_dict(plain.to_dict()).clip == float("inf")
