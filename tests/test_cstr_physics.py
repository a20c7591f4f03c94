"""The classic CSTR against the literature (Seborg; Henson & Seborg) and the solver against a tight reference."""

import numpy as np
import pytest

from plants.reactor import cstr


def test_one_stable_low_state_at_290():
    states = cstr.steady_states(290.0)
    assert len(states) == 1
    Ca, T, stable = states[0]
    assert stable and T < 320 and Ca > 0.9


def test_three_states_at_300_low_stable_middle_saddle():
    states = cstr.steady_states(300.0)
    assert len(states) == 3
    (Ca_lo, T_lo, st_lo), (Ca_mid, T_mid, _), (Ca_hi, T_hi, _) = states
    assert st_lo
    assert Ca_lo == pytest.approx(0.877, abs=1e-3) and T_lo == pytest.approx(324.5, abs=0.05)
    eig = np.linalg.eigvals(cstr.classic_jacobian((Ca_mid, T_mid), 300.0))
    assert np.all(np.isreal(eig)) and eig.real.min() < 0 < eig.real.max(), "middle state must be a saddle"
    assert T_lo < T_mid < T_hi


def test_one_ignited_stable_state_at_310():
    states = cstr.steady_states(310.0)
    assert len(states) == 1
    Ca, T, stable = states[0]
    assert stable
    assert Ca == pytest.approx(0.099, abs=1e-3) and T == pytest.approx(383.9, abs=0.05)


@pytest.mark.parametrize("Tc", [304.0, 305.0, 305.5])
def test_relaxation_oscillations_between_303_and_306(Tc):
    x = cstr.integrate((0.5, 350.0), np.full(1500, Tc), 0.1)
    T = x[500:, 1]  # after the transient
    assert T.max() - T.min() > 20.0, "sustained oscillation expected"
    peaks = np.nonzero((T[1:-1] > T[:-2]) & (T[1:-1] > T[2:]) & (T[1:-1] > T.mean() + 10))[0]
    assert len(peaks) >= 3, "repeated temperature spikes expected"
    assert np.all(np.isfinite(x))


def test_no_oscillation_outside_the_band():
    for Tc in (300.0, 310.0):
        T = cstr.integrate((0.877, 324.5) if Tc == 300 else (0.1, 384.0), np.full(600, Tc), 0.1)[300:, 1]
        assert T.max() - T.min() < 0.5


def test_integrate_matches_tight_reference_through_ignition():
    Tc = np.concatenate([np.full(100, 300.0), np.full(100, 312.0), np.full(100, 296.0)])  # ignition, extinction
    x = cstr.integrate((0.877, 324.5), Tc, 0.1)
    ref = cstr.integrate((0.877, 324.5), Tc, 0.1, rtol=1e-12, atol=1e-12)
    assert ref[:, 1].max() > 380, "the input must ignite the reactor"
    rel = np.abs(x - ref) / np.maximum(np.abs(ref), 1e-3)
    assert rel.max() < 1e-5


def test_jacket_free_model_reduces_to_classic():
    rng = np.random.default_rng(0)
    x = np.stack([rng.uniform(0.05, 1, 50), rng.uniform(0, 0.9, 50), rng.uniform(300, 450, 50), np.zeros(50)])
    Tc = rng.uniform(280, 320, 50)
    full = cstr.rhs(x, cstr.CLASSIC, Tc, 100.0)
    classic = cstr.classic_rhs(x[[0, 2]], Tc)
    np.testing.assert_allclose(full[[0, 2]], classic, rtol=1e-13)
    assert np.all(full[3] == 0)


def test_classic_jacobian_matches_finite_differences():
    x0, Tc = np.array([0.5, 350.0]), 300.0
    J = cstr.classic_jacobian(x0, Tc)
    for j, h in enumerate((1e-7, 1e-5)):
        e = np.zeros(2)
        e[j] = h
        fd = (cstr.classic_rhs(x0 + e, Tc) - cstr.classic_rhs(x0 - e, Tc)) / (2 * h)
        np.testing.assert_allclose(J[:, j], fd, rtol=1e-6)


def test_bad_arguments_raise():
    with pytest.raises(ValueError):
        cstr.integrate((0.5, 350.0), [300.0, np.nan], 0.1)
    with pytest.raises(ValueError):
        cstr.integrate((0.5, 350.0), [300.0], 0.0)
    with pytest.raises(ValueError):
        cstr.steady_states(300.0, cstr.CSTRParams())  # jacketed params are not the classic model
    with pytest.raises(ValueError):
        cstr.CSTRParams(V_L=-1.0)


@pytest.mark.parametrize("jacket", [True, False])
def test_folded_rhs_is_the_same_model(jacket):
    rng = np.random.default_rng(1)
    m = 40
    p = cstr.CSTRParams(jacket_dynamics=jacket)
    x = np.stack([rng.uniform(0.01, 1, m), rng.uniform(0, 1, m), rng.uniform(300, 500, m), rng.uniform(280, 330, m)])
    inputs = (rng.uniform(280, 310, m), rng.uniform(20, 200, m), rng.uniform(340, 360, m), rng.uniform(0.9, 1.1, m),
              rng.uniform(0.5, 1, m), rng.uniform(0.5, 1.5, m))
    ks, us = rng.uniform(0.3, 1, m), rng.uniform(0.3, 1, m)
    ref = cstr.rhs(x, p, inputs[0], inputs[1], inputs[2], inputs[3], inputs[4] * ks, inputs[5] * us)
    np.testing.assert_allclose(cstr.FoldedRhs(p, *inputs)(x, ks, us), ref, rtol=1e-10, atol=1e-9)
