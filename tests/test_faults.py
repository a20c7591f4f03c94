"""Each fault acts from its onset with its magnitude, and a runaway is recorded, never a crash or a NaN."""

import numpy as np
import pytest

from plants.reactor import faults, policies, simulate

ONSET = 3.0  # min


def _run(spec, policy="prbs", steps=100, seed=2):
    cfg = simulate.ReactorCampaign(steps=steps, faults=(spec,), policy=policies.PolicyConfig(kind=policy))
    run = simulate.simulate(cfg, seed, [0])[0]
    return cfg, run, run.t_min >= ONSET


def test_catalyst_decay_and_fouling_decay_exponentially_from_onset():
    for kind, key in (("catalyst_decay", "k_factor"), ("fouling", "UA_factor")):
        _, run, after = _run(f"{kind}:0.2@{ONSET}", steps=100)
        clean = run.plan.disturbances[key]
        ratio = run.state[key] / clean
        np.testing.assert_allclose(ratio[~after], 1.0)
        np.testing.assert_allclose(ratio[after], np.exp(-0.2 * (run.t_min[after] - ONSET)), rtol=1e-12)


def test_fouling_slows_the_cooling_that_the_physics_sees():
    cfg = simulate.ReactorCampaign(steps=200, faults=("fouling:0.5@1",), disturbances=simulate.disturbances
                                   .DisturbanceConfig(enabled=False),
                                   policy=policies.PolicyConfig(kind="constant", low=290, high=290.001))
    fouled = simulate.simulate(cfg, 0, [0])[0]
    clean = simulate.simulate(simulate.ReactorCampaign(steps=200, disturbances=cfg.disturbances, policy=cfg.policy),
                              0, [0])[0]
    # less heat removed: the reactor runs hotter and the jacket cooler
    assert fouled.state["T_K"][-1] > clean.state["T_K"][-1] + 1.0
    assert fouled.state["Tj_K"][-1] < clean.state["Tj_K"][-1]


def test_cooling_failure_steps_the_applied_coolant_temperature():
    _, run, after = _run(f"cooling_failure:12@{ONSET}")
    np.testing.assert_allclose(run.state["coolant_inlet_K"] - run.action, np.where(after, 12.0, 0.0))


def test_sensor_faults_corrupt_only_the_reading():
    cfg, bias, after = _run(f"sensor_bias:3@{ONSET}", policy="constant")
    readings, _ = simulate.measure(cfg, bias)
    err = readings["T_K"] - bias.state["T_K"] - bias.plan.noise["T_K"]
    np.testing.assert_allclose(err, np.where(after, 3.0, 0.0), atol=1e-9)
    cfg, drift, after = _run(f"sensor_drift:0.5@{ONSET}", policy="constant")
    readings, _ = simulate.measure(cfg, drift)
    err = readings["T_K"] - drift.state["T_K"] - drift.plan.noise["T_K"]
    np.testing.assert_allclose(err, np.where(after, 0.5 * (drift.t_min - ONSET), 0.0), atol=1e-9)
    # an open-loop policy does not see the reading, so the true state is the fault-free one
    clean = simulate.simulate(simulate.ReactorCampaign(steps=100, policy=cfg.policy), 2, [0])[0]
    np.testing.assert_array_equal(clean.state["T_K"], drift.state["T_K"])


def test_biased_sensor_misleads_the_pi_controller():
    cfg, run, after = _run(f"sensor_bias:5@{ONSET}", policy="pi", steps=300)
    clean = simulate.simulate(simulate.ReactorCampaign(steps=300, policy=cfg.policy), 2, [0])[0]
    assert not np.array_equal(clean.action[after], run.action[after])
    np.testing.assert_array_equal(clean.action[~after], run.action[~after])


def test_stuck_valve_freezes_the_applied_input():
    _, run, after = _run(f"stuck_valve@{ONSET}", policy="sine")
    applied = run.state["coolant_inlet_K"]
    assert np.ptp(run.action[after]) > 1.0, "the policy keeps moving"
    assert np.ptp(applied[after]) == 0.0 and applied[after][0] == run.action[after][0]
    np.testing.assert_array_equal(applied[~after], run.action[~after])


def test_runaway_is_an_event_not_a_crash():
    cfg = simulate.ReactorCampaign(steps=300, faults=("cooling_failure:25@2",),
                                   policy=policies.PolicyConfig(kind="constant", low=297, high=299))
    runs = simulate.simulate(cfg, 0, range(3))
    for run in runs:
        assert all(np.all(np.isfinite(v)) for v in run.state.values())
        over = np.nonzero(run.state["T_K"] > cfg.safety_limit_K)[0]
        assert over.size, "a 25 K cooling failure near ignition must run away"
        (event,) = [e for e in run.events if e["kind"] == "runaway"]
        assert event["t_min"] == pytest.approx(run.t_min[over[0]])


def test_fault_specs_are_validated():
    assert faults.parse("fouling:0.1@20") == ("fouling", 0.1, 20.0)
    assert faults.parse("stuck_valve") == ("stuck_valve", None, None)
    for bad in ("fouling:x", "nope", "fouling@-1", "fouling:inf"):
        with pytest.raises(ValueError):
            faults.parse(bad)
    with pytest.raises(ValueError):
        simulate.ReactorCampaign(faults=("meltdown",))
