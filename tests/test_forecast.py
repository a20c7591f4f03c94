"""The reactor's own forecast (plants/reactor/forecast.py) against the runs it forecasts: real simulated and recorded
campaigns, read back from their MCAP files."""

import numpy as np
import pytest

from plants.reactor import campaign, sensors, simulate
from plants.reactor.forecast import forecast
from plants.recording import read

S, H = 20, 40


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("forecast")
    cfg = simulate.ReactorCampaign(steps=120, sensors=sensors.SensorConfig(n_wavelengths=64))
    campaign.run_campaign(cfg, root / "reactor", runs=3, seed=5)
    quiet = simulate.ReactorCampaign(steps=120, sensors=sensors.SensorConfig(n_wavelengths=64),
                                     disturbances=simulate.disturbances.DisturbanceConfig(enabled=False))
    campaign.run_campaign(quiet, root / "quiet", runs=1, seed=5)
    return [read(p) for p in sorted((root / "reactor").glob("*.mcap"))], read(root / "quiet" / "run-00000.mcap")


def test_known_disturbances_reproduce_the_recorded_state(runs):
    for rec in runs[0]:
        f = forecast(rec, S, H, "known")
        state = rec.channel("/cstr/state").data
        assert np.abs(f["/cstr/sensors"]["T_K"] - state["T_K"][S + 1:S + 1 + H]).max() < 1e-4
        assert np.abs(f["/cstr/sensors"]["Tj_K"] - state["Tj_K"][S + 1:S + 1 + H]).max() < 1e-4


def test_forecast_errors_are_the_instruments_noise(runs):
    """Readings minus the known-disturbance forecast: each scalar's noise standard deviation, and the spectrum's
    noise plus the little its baseline walks over the horizon."""
    recs = runs[0]
    cfg = sensors.SensorConfig(n_wavelengths=64)
    for name in sensors.SCALARS:
        err = np.concatenate([rec.channel("/cstr/sensors").data[name][S + 1:S + 1 + H]
                              - forecast(rec, S, H)["/cstr/sensors"][name] for rec in recs])
        assert np.std(err) == pytest.approx(cfg.sigma(name), rel=0.25), name
        assert abs(np.mean(err)) < 4 * cfg.sigma(name) / np.sqrt(len(err)) + 1e-9, name
    err = np.concatenate([rec.channel("/cstr/spectrum").data["absorbance"][S + 1:S + 1 + H]
                          - forecast(rec, S, H)["/cstr/spectrum"]["absorbance"] for rec in recs])
    assert cfg.spectrum_sigma_AU < np.std(err) < 1.6 * cfg.spectrum_sigma_AU


def test_held_disturbances_differ_only_where_disturbances_act(runs):
    rec = runs[0][0]
    known, held = forecast(rec, S, H, "known"), forecast(rec, S, H, "held")
    assert np.abs(known["/cstr/sensors"]["T_K"] - held["/cstr/sensors"]["T_K"]).max() > 1e-3
    quiet = runs[1]
    known, held = forecast(quiet, S, H, "known"), forecast(quiet, S, H, "held")
    np.testing.assert_allclose(known["/cstr/sensors"]["T_K"], held["/cstr/sensors"]["T_K"], atol=1e-9)


def test_bad_requests_raise(runs):
    rec = runs[0][0]
    with pytest.raises(ValueError, match="past its 120 samples"):
        forecast(rec, 100, 20)
    with pytest.raises(ValueError, match="disturbances must be one of"):
        forecast(rec, S, H, "guessed")
