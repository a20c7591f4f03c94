"""The vectorised campaign integrator against per-run solve_ivp references, runaway runs included."""

import numpy as np
import pytest

from plants.reactor import policies, simulate
from plants.reactor.batch_solver import integrate_sampled

STATE = ("Ca_mol_per_L", "Cb_mol_per_L", "T_K", "Tj_K")


def _rel_error(a, b):
    """Componentwise relative error at the sample instants; concentrations below 1e-3 mol/L count absolutely."""
    worst = 0.0
    for ra, rb in zip(a, b):
        for k in STATE:
            worst = max(worst, float(np.max(np.abs(ra.state[k] - rb.state[k]) / np.maximum(np.abs(rb.state[k]), 1e-3))))
    return worst


@pytest.fixture(scope="module")
def igniting_campaign():
    # a coolant range that straddles the ignition point, and faults, so that the batch holds runaway runs
    cfg = simulate.ReactorCampaign(steps=200, faults=("random",), fault_probability=0.6,
                                   policy=policies.PolicyConfig(low=286.0, high=302.0))
    return cfg, list(range(10))


def test_batch_matches_dop853_reference_including_runaways(igniting_campaign):
    cfg, idx = igniting_campaign
    batch = simulate.simulate(cfg, 7, idx)
    ref = simulate.simulate(cfg, 7, idx, integrator="solve_ivp", method="DOP853", rtol=1e-12,
                            atol=[1e-14, 1e-14, 1e-12, 1e-12])
    ignited = sum(r.state["T_K"].max() > 370 for r in ref)
    assert 2 <= ignited < len(idx), f"the test needs quiet and igniting runs, got {ignited} igniting"
    assert any(e["kind"] == "runaway" for r in batch for e in r.events)
    assert _rel_error(batch, ref) <= 1e-4


def test_batch_matches_radau_reference_on_a_runaway():
    cfg = simulate.ReactorCampaign(steps=120, disturbances=simulate.disturbances.DisturbanceConfig(enabled=False),
                                   policy=policies.PolicyConfig(kind="constant", low=300.0, high=300.5))
    batch = simulate.simulate(cfg, 0, [0])
    ref = simulate.simulate(cfg, 0, [0], integrator="solve_ivp", method="Radau", rtol=1e-12,
                            atol=[1e-14, 1e-14, 1e-12, 1e-12])
    assert ref[0].state["T_K"].max() > 400
    assert _rel_error(batch, ref) <= 1e-4


def test_a_run_does_not_depend_on_its_batch(igniting_campaign):
    cfg, idx = igniting_campaign
    together = simulate.simulate(cfg, 7, idx)
    alone = simulate.simulate(cfg, 7, [idx[3]])[0]
    for k, v in alone.state.items():
        np.testing.assert_array_equal(v, together[3].state[k])
    np.testing.assert_array_equal(alone.action, together[3].action)


def test_quiet_runs_take_few_steps_while_a_runaway_takes_many(igniting_campaign):
    cfg, idx = igniting_campaign
    runs = simulate.simulate(cfg, 7, idx)
    quiet = [r for r in runs if r.state["T_K"].max() < 360]
    hot = [r for r in runs if r.state["T_K"].max() > 400]
    assert quiet and hot
    # a quiet run takes exactly the steps it takes alone: the igniting runs beside it do not shrink its steps
    for r in quiet[:3]:
        assert simulate.simulate(cfg, 7, [r.plan.index])[0].integrator_steps == r.integrator_steps
    assert np.median([r.integrator_steps for r in hot]) > np.median([r.integrator_steps for r in quiet])


def test_solver_on_linear_system_with_known_solution():
    lam = np.array([-0.5, -50.0, -900.0])  # up to the stiffness of a runaway

    def f(t, x, idx):
        return lam[idx] * x

    samples = {}

    def on_sample(idx, k, x):
        for i, kk, xx in zip(idx, k, x[0]):
            samples[(int(i), int(kk))] = xx

    integrate_sampled(f, np.ones((1, 3)), 0.1, 5, 1e-9, [1e-12], on_sample)
    for i in range(3):
        for k in range(6):
            assert samples[(i, k)] == pytest.approx(np.exp(lam[i] * 0.1 * k), rel=1e-6, abs=1e-12)
