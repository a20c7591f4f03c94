"""The reactor EKF of the fault-detection study (``monitoring.study.ekf``) on real simulated runs: unit innovations
in normal operation, and a 1 K thermocouple bias that its CUSUM finds within the 2-minute deadline, because the pressure, which the same
temperature sets, disagrees with it for as long as the bias lasts."""

import numpy as np
import pytest

from plants.reactor import campaign, policies, sensors, simulate
from plants.recording import Columns, read
from worldmodel.monitoring import innovation as I
from worldmodel.monitoring.study.ekf import ReactorEKF
from worldmodel.monitoring.threshold import threshold

TOPICS = ("/cstr/sensors", "/cstr/spectrum")
PI = policies.PolicyConfig("pi", setpoint_high_K=335.0)


def _runs(folder):
    recs = [read(p) for p in sorted(folder.glob("run-*.mcap"))]
    out = []
    for r in recs:
        obs = np.concatenate([r.channel(t).matrix() for t in TOPICS], 1)
        out.append((obs, r.channel("/cstr/action").matrix()))
    return recs, out


@pytest.fixture(scope="module")
def campaigns(tmp_path_factory):
    root = tmp_path_factory.mktemp("ekf")
    cfg = simulate.ReactorCampaign(steps=300, policy=PI, sensors=sensors.SensorConfig(n_wavelengths=64))
    campaign.run_campaign(cfg, root / "normal", runs=6, seed=3)
    bias = simulate.ReactorCampaign(steps=300, policy=PI, sensors=sensors.SensorConfig(n_wavelengths=64),
                                    faults=("sensor_bias:1@15",))
    campaign.run_campaign(bias, root / "bias", runs=3, seed=4)
    return _runs(root / "normal"), _runs(root / "bias")


def test_innovations_are_unit_noise_in_normal_operation(campaigns):
    (recs, runs), _ = campaigns
    cols = Columns.of_specs([recs[0].channels[t].spec for t in TOPICS])
    ekf = ReactorEKF(recs[0].metadata, cols)
    nus = ekf.run_innovations(runs, batch=4)  # two batches: 4 and 2 runs
    assert all(np.isnan(n[0]).all() and np.isfinite(n[1:]).all() for n in nus)
    one = ekf.run_innovations(runs[5:])[0]  # a run's innovations do not depend on its batch
    assert np.allclose(one, nus[5], rtol=1e-5, atol=1e-7, equal_nan=True)
    nu = np.concatenate([n[20:] for n in nus])
    for name, sl in cols.fields():
        v = nu[:, sl].ravel()
        robust = 1.4826 * np.median(np.abs(v - np.median(v)))
        assert abs(np.mean(v)) < 0.15 and 0.75 < robust < 1.25, (name, np.mean(v), robust)


def test_a_one_kelvin_thermocouple_bias_is_found_within_a_minute(campaigns):
    (recs, runs), (bias_recs, bias_runs) = campaigns
    cols = Columns.of_specs([recs[0].channels[t].spec for t in TOPICS])
    fields = cols.fields()
    ekf = ReactorEKF(recs[0].metadata, cols)
    normal = ekf.run_innovations(runs)
    model = I.fit(normal, fields, warmup=20, signals=[o for o, _ in runs])
    h = threshold([I.statistic(model, n, 20) for n in normal], 0.0, 20)  # above every normal step
    onset = 150  # 15 min at 0.1 min a sample
    for nu in ekf.run_innovations(bias_runs):
        c = I.statistic(model, nu, 20)
        assert not (c[20:onset] > h).any()
        first = np.flatnonzero(c[onset:] > h)
        assert len(first) and first[0] <= 20, first[:3]  # within the 2-minute deadline
        # the pressure disagrees with the biased temperature for as long as the bias lasts
        p = nu[onset + 20:, dict(fields)["/cstr/sensors/P_kPa"]][:, 0]
        assert abs(np.mean(p)) > 1.0, np.mean(p)
