"""The parity term (``monitoring.parity``) on real simulated reactor runs: it finds the one instantaneous relation
among the reactor's scalar readings (the headspace pressure fixes the temperature), leaves the readings that
only the dynamics tie (jacket, coolant) alone, gives unit white noise in normal operation, and a 1 K thermocouple
bias moves its residual by several standard deviations for as long as the bias lasts; the monitor's calibration
carries it into its CUSUM and names the temperature."""

import numpy as np
import pytest

from plants.reactor import campaign, policies, sensors, simulate
from plants.recording import Columns, read
from worldmodel.monitoring import innovation as I
from worldmodel.monitoring import parity as Par
from worldmodel.monitoring import score as M
from worldmodel.monitoring.filter import MonitorConfig, Trace

TOPICS = ("/cstr/sensors", "/cstr/spectrum")
PI = policies.PolicyConfig("pi", setpoint_high_K=335.0)


def _obs(folder):
    recs = [read(p) for p in sorted(folder.glob("run-*.mcap"))]
    return recs, [np.concatenate([r.channel(t).matrix() for t in TOPICS], 1).astype(np.float64) for r in recs]


@pytest.fixture(scope="module")
def campaigns(tmp_path_factory):
    root = tmp_path_factory.mktemp("parity")
    cfg = simulate.ReactorCampaign(steps=300, policy=PI, sensors=sensors.SensorConfig(n_wavelengths=64))
    campaign.run_campaign(cfg, root / "normal", runs=8, seed=3)
    bias = simulate.ReactorCampaign(steps=300, policy=PI, sensors=sensors.SensorConfig(n_wavelengths=64),
                                    faults=("sensor_bias:1@15",))
    campaign.run_campaign(bias, root / "bias", runs=3, seed=4)
    recs, normal = _obs(root / "normal")
    return Columns.of_specs([recs[0].channels[t].spec for t in TOPICS]), normal, _obs(root / "bias")


def test_the_pressure_temperature_relation_is_found_once(campaigns):
    cols, normal, _ = campaigns
    fields = cols.fields()
    par = Par.fit(normal[:6], fields, warmup=20)
    names = [fields[f][0] for f in par.field]
    assert len(par) == 1 and names[0].split("/")[-1] in ("T_K", "P_kPa"), names  # one relation, seen from one end
    inputs = [fields[f][0].split("/")[-1] for f in par.input_fields()[0]]
    assert inputs == [{"T_K": "P_kPa", "P_kPa": "T_K"}[names[0].split("/")[-1]]], inputs  # from the other alone
    assert par.ratio[0] < 0.1
    r = np.concatenate([par.residuals(o)[20:, 0] for o in normal[6:]])  # runs it was not fitted on
    robust = 1.4826 * np.median(np.abs(r - np.median(r)))
    assert abs(np.median(r)) < 0.3 and 0.7 < robust < 1.4, (np.median(r), robust)
    lag1 = np.corrcoef(r[1:], r[:-1])[0, 1]
    assert abs(lag1) < 0.2, lag1  # white: the sensors' noise, not the dynamics
    again = Par.ParityModel.from_dict(par.to_dict())
    assert np.allclose(again.residuals(normal[7]), par.residuals(normal[7]))


def test_no_relation_without_one(campaigns):
    cols, normal, _ = campaigns
    fields = cols.fields()
    scrambled = [o.copy() for o in normal[:6]]
    rng = np.random.default_rng(0)
    for o in scrambled:  # the pressure replaced by noise of its own: nothing ties the readings at an instant
        o[:, fields[2][1]] = rng.normal(110.0, 3.0, (len(o), 1))
    assert len(Par.fit(scrambled, fields, warmup=20)) == 0
    assert len(Par.fit([o[:, 5:] for o in normal[:6]], [("/s", slice(0, 64))], warmup=20)) == 0  # a spectrum alone


def test_a_one_kelvin_bias_breaks_the_relation_while_it_lasts(campaigns):
    cols, normal, (bias_recs, bias) = campaigns
    fields = cols.fields()
    par = Par.fit(normal, fields, warmup=20)
    for rec, o in zip(bias_recs, bias):
        onset = int(np.searchsorted(rec.channel("/cstr/sensors").t_ns / 60e9, 15.0))
        r = par.residuals(o)[:, 0]
        before, after = np.median(r[20:onset]), np.median(r[onset + 1:])
        assert abs(after - before) > 3.0, (before, after)  # 1 K against ~0.23 K of parity noise


def _traces(runs, rng):
    """Traces whose forecasts are noise around the truth: what a model's trace carries, with the readings."""
    return [Trace(rng.gamma(2.0, 1.0, len(o)), rng.normal(0, 0.3, o.shape), np.full(o.shape, 0.01),
                  np.zeros(o.shape), np.zeros((len(o), 1)), np.zeros(o.shape), o) for o in runs]


def test_the_monitor_carries_the_relation_into_its_cusum(campaigns):
    cols, normal, (bias_recs, bias) = campaigns
    fields = cols.fields()
    rng = np.random.default_rng(1)
    cfg = MonitorConfig(warmup=20, false_alarm_rate=0.01, terms=("innovation", "parity"))
    cal = M.fit_calibration(_traces(normal, rng), cols, cfg)
    assert cal.parity is not None and len(cal.parity) == 1
    d_innov = len(I.fit([M.innovations(t, M.Calibration.from_dict({**cal.to_dict(), "parity": None}))
                         for t in _traces(normal, rng)], fields, components=2).center)
    assert len(cal.cusum.center) == d_innov + 1 and cal.cusum.feature_field[-1] == cal.parity.field[0]
    again = M.Calibration.from_dict(cal.to_dict())
    for rec, o in zip(bias_recs, bias):
        tr = _traces([o], rng)[0]
        out = M.score_run(tr, again, fields)
        onset = int(np.searchsorted(rec.channel("/cstr/sensors").t_ns / 60e9, 15.0))
        over = np.flatnonzero(out["cusum"][onset:] > again.cusum_threshold)
        assert len(over) and over[0] <= 20, over[:3]  # within 2 min (20 steps of 0.1 min)
        for f in [cal.parity.field[0], *cal.parity.input_fields()[0]]:  # both readings of the relation named
            assert np.nanmax(out["cusum_z"][onset:onset + 20, f]) >= 1.0, fields[f][0]
