"""Alarm thresholds, classical detectors and the fault-detection figures of merit, against hand computations."""

import numpy as np
import pytest


def test_baselines_and_detection_metrics_against_hand_computations():
    from worldmodel.monitoring.study import detection as det
    from worldmodel.monitoring.study import detectors as B
    from worldmodel.monitoring import episodes as E

    rng = np.random.default_rng(1)
    latent = rng.normal(size=(2000, 2))
    x = latent @ rng.normal(size=(2, 6)) + 0.05 * rng.normal(size=(2000, 6))
    obs, act = x[:, :5], x[:, 5:]
    pca = B.PCADetector(0, variance=0.95).fit([(obs, act)])
    assert pca.pca.components == 2  # two latent factors carry the variance
    xs = (x - x.mean(0)) / x.std(0)
    lam, vec = np.linalg.eigh(np.cov(xs.T))
    P, L = vec[:, ::-1][:, :2], lam[::-1][:2]
    st = pca.statistics(obs[:50], act[:50])
    t = xs[:50] @ P
    np.testing.assert_allclose(st["t2"], (t ** 2 / L).sum(1), rtol=1e-6)
    np.testing.assert_allclose(st["spe"], ((xs[:50] - t @ P.T) ** 2).sum(1), rtol=1e-6, atol=1e-9)
    lag = B.lagged(np.arange(12.0).reshape(6, 2), 2)
    assert np.isnan(lag[:2]).all() and lag[2].tolist() == [4, 5, 2, 3, 0, 1]
    # ARX recovers a linear system o_t = 0.9 o_{t-1} + 0.5 u_t: residuals at the noise level
    u = rng.normal(size=(3000, 1))
    o = np.zeros((3000, 1))
    for k in range(1, 3000):
        o[k] = 0.9 * o[k - 1] + 0.5 * u[k] + 0.01 * rng.normal()
    arx = B.ARXDetector(ridge=1e-9).fit([(o, u)])
    r = arx.residuals(o, u)[1:, 0] * arx.o_std[0]
    assert np.isnan(arx.residuals(o, u)[0]).all() and abs(np.std(r) - 0.01) < 0.001
    # detection figures of merit from hand-made flags: 100 steps of 0.1 min, onset 5.05 min (first sample 51)
    fault = det.Scenario("f", "fouling", 0.05, 5.05, 100, 0.1)
    flags = np.zeros(100, bool)
    flags[[10, 60, 61, 62, 99]] = True
    m = det.run_metrics(flags, fault, warmup=5)
    assert (m["pre_samples"], m["pre_flagged"], m["post_samples"], m["post_flagged"]) == (46, 1, 49, 4)
    assert m["delay_min"] == pytest.approx(6.0 - 5.05)
    normal = det.run_metrics(np.r_[np.zeros(90, bool), np.ones(10, bool)], det.Scenario("n", "normal", None, None,
                                                                                        100, 0.1), warmup=5)
    tab = det.table({"d": [m, normal]}, 0.01)
    assert tab["false_alarm_rate"]["d"] == pytest.approx(10 / 95)
    assert tab["faults"]["fouling"]["d"]["fdr"] == pytest.approx(4 / 49)
    assert E.flagged(np.arange(10.0), 4.5, warmup=7).tolist() == [False] * 7 + [True] * 3


def test_threshold_is_the_quantile_of_the_normal_steps_after_the_warmup():
    from worldmodel.monitoring.threshold import threshold

    assert threshold([np.arange(100.0)], 0.1, warmup=0) == 90.0
    # warm-up steps of every run and non-finite steps are left out; the values are pooled over the runs
    runs = [np.r_[np.full(5, 1e9), np.arange(50.0)], np.r_[np.full(5, 1e9), np.nan, np.arange(50.0, 100.0)]]
    assert threshold(runs, 0.1, warmup=5) == 90.0
    assert threshold([np.arange(10.0)], 0.0) == 9.0  # rate 0: the largest value
    x = np.random.default_rng(0).gamma(2.0, size=1001).astype(np.float32)
    assert threshold([x], 0.01, method="linear") == float(np.percentile(x, 99))  # np.percentile's interpolation
    assert threshold([x], 0.01) == float(np.sort(x)[990])  # 'higher': one of the values
    with pytest.raises(ValueError, match="no finite values"):
        threshold([np.full(10, np.nan)], 0.01)


def test_detectability_bound_is_the_neyman_pearson_power_of_the_fault_effect_since_onset():
    from scipy.stats import norm

    from worldmodel.monitoring.study import detection as det

    sc = det.Scenario("f", "sensor_drift", 0.05, 5.0, 100, 0.1)  # onset at sample 50
    none = det.detectability(np.zeros((100, 3)), sc, warmup=5, rate=0.01)
    assert none["post_samples"] == 50 and none["post_flagged"] == pytest.approx(0.5)  # the false-alarm rate
    assert none["delay_min"] is None
    step = det.detectability(np.r_[np.zeros((50, 3)), np.full((50, 3), 10.0)], sc, warmup=5, rate=0.01)
    assert step["post_flagged"] > 49.9 and step["delay_min"] == 0.0
    ramp = np.zeros((100, 2))
    ramp[50:, 0] = 0.1 * np.arange(50)  # a drift in one column: the evidence grows as the sum of squares
    r = det.detectability(ramp, sc, warmup=5, rate=0.01)
    energy = np.cumsum(ramp[50:, 0] ** 2)
    assert r["post_flagged"] == pytest.approx(norm.cdf(np.sqrt(energy) - norm.ppf(0.99)).sum())
    first_half = int(np.flatnonzero(np.sqrt(energy) >= norm.ppf(0.99))[0])
    assert r["delay_min"] == pytest.approx(first_half * 0.1)
    assert r["post_flagged"] < 0.8 * r["post_samples"]  # a slow drift is out of reach at first
    pre_fault = np.r_[np.full((50, 2), 5.0), np.zeros((50, 2))]
    assert det.detectability(pre_fault, sc, 5, 0.01)["post_flagged"] == pytest.approx(0.5)  # only after onset
    m = det.run_metrics(np.ones(100, bool), sc, warmup=5)
    tab = det.table({"d": [m]}, 0.01, bound=[r])
    assert tab["bound"]["faults"]["sensor_drift"]["fdr"] == pytest.approx(r["post_flagged"] / 50)
    assert det.targets(tab, "d")["fdr:sensor_drift"]["bound"] == pytest.approx(r["post_flagged"] / 50)
    assert "bound" in det.format_table(tab)
