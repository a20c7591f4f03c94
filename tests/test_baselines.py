"""Baselines and scores against systems and distributions with known answers: ARX on a simulated linear system,
persistence on constant runs, CRPS and interval coverage against Gaussian closed forms."""

from math import erf, pi, sqrt

import numpy as np
import pytest

from worldmodel.evaluation import metrics
from worldmodel.evaluation.baselines import ARX, persistence, select_lags
from worldmodel.data.loader import Episode

O, A = 3, 2


def _linear_system(rng, p=2, q=3, radius=0.8):
    """Random stable y_t = sum_i A_i y_{t-i} + sum_j B_j u_{t-j} + c: (A (p, O, O), B (q, O, A), c (O,))."""
    while True:
        As = rng.normal(size=(p, O, O)) * 0.5
        companion = np.zeros((p * O, p * O))
        companion[:O] = np.concatenate(list(As), 1)
        companion[O:, :-O] = np.eye((p - 1) * O)
        rho = np.abs(np.linalg.eigvals(companion)).max()
        if rho > 0.3:
            break
    s = radius / rho  # A_i -> s^i A_i scales every eigenvalue of the companion matrix by s
    As *= (s ** np.arange(1, p + 1))[:, None, None]
    return As, rng.normal(size=(q, O, A)), rng.normal(size=O)


def _simulate(rng, As, Bs, c, runs=6, T=150, noise=None):
    """Runs of the system under random inputs; noise: (O, O) covariance of e_t, or None."""
    p, q = len(As), len(Bs)
    m = max(p, q)
    eps = []
    for r in range(runs):
        u = rng.normal(size=(T, A))
        y = np.zeros((T, O))
        y[:m] = rng.normal(size=(m, O))
        for t in range(m, T):
            y[t] = sum(As[i] @ y[t - 1 - i] for i in range(p)) + sum(Bs[j] @ u[t - 1 - j] for j in range(q)) + c
            if noise is not None:
                y[t] += rng.multivariate_normal(np.zeros(O), noise)
        eps.append(Episode(f"run-{r}", y, u))
    return eps


IDENTITY = dict(obs_mean=np.zeros(O), obs_std=np.ones(O), act_mean=np.zeros(A), act_std=np.ones(A))


def test_arx_recovers_a_known_linear_system_exactly():
    rng = np.random.default_rng(0)
    As, Bs, c = _linear_system(rng, p=2, q=3)
    eps = _simulate(rng, As, Bs, c)
    fit = ARX.fit(eps, p=2, q=3, ridge=0.0, **IDENTITY)
    A_hat, B_hat, c_hat = fit.lag_matrices()
    np.testing.assert_allclose(A_hat, As, atol=1e-9)
    np.testing.assert_allclose(B_hat, Bs, atol=1e-9)
    np.testing.assert_allclose(c_hat, c, atol=1e-9)
    assert fit.rows == 6 * (150 - 3)
    assert np.abs(fit.noise_cov).max() < 1e-18
    # the companion matrix of the true A_1, A_2
    companion = np.zeros((2 * O, 2 * O))
    companion[:O] = np.concatenate(list(As), 1)
    companion[O:, :O] = np.eye(O)
    assert fit.spectral_radius() == pytest.approx(np.abs(np.linalg.eigvals(companion)).max(), rel=1e-9)


def test_arx_open_loop_rollout_follows_the_system_with_the_models_action_alignment():
    rng = np.random.default_rng(1)
    As, Bs, c = _linear_system(rng, p=2, q=2)
    eps = _simulate(rng, As, Bs, c, runs=4, T=120)
    # default normalisation (the runs' own mean and std) and the default ridge: close, not exact
    fit = ARX.fit(eps[:3], p=2, q=2)
    C, H = 10, 40
    obs = np.stack([eps[3].obs[s:s + C + H] for s in (0, 30, 70)])
    act = np.stack([eps[3].action[s:s + C + H] for s in (0, 30, 70)])
    truth = obs[:, C:].copy()
    blind = obs.copy()
    blind[:, C:] = np.nan  # the rollout must not look past the context
    act[:, C + H - 1] = np.nan  # nor use the action of the last predicted step (it acts on the step after)
    pred = fit.predict(blind, act, C, H)
    assert pred.shape == (3, H, O) and np.isfinite(pred).all()
    scale = np.concatenate([e.obs for e in eps]).std(0)
    assert np.abs((pred - truth) / scale).max() < 1e-2  # the ridge shrinks the coefficients a little
    exact = ARX.fit(eps[:3], p=2, q=2, ridge=0.0, **IDENTITY).predict(blind, act, C, H)
    np.testing.assert_allclose(exact, truth, rtol=1e-7, atol=1e-7)
    # shifting the actions by one step (y_t driven by u_t instead of u_{t-1}) breaks it: the alignment matters
    shifted = np.concatenate([act[:, 1:], act[:, -1:]], 1)
    shifted[:, C + H - 2:] = 0
    assert np.abs(ARX.fit(eps[:3], p=2, q=2, ridge=0.0, **IDENTITY).predict(blind, shifted, C, H) - truth).max() > 0.1


def test_arx_noise_covariance_and_samples_match_the_simulated_noise():
    rng = np.random.default_rng(2)
    As, Bs, c = _linear_system(rng, p=1, q=1, radius=0.5)
    L = rng.normal(size=(O, O)) * 0.3
    noise = L @ L.T + 0.01 * np.eye(O)
    eps = _simulate(rng, As, Bs, c, runs=8, T=400, noise=noise)
    fit = ARX.fit(eps, p=1, q=1, ridge=0.0, **IDENTITY)
    np.testing.assert_allclose(fit.noise_cov, noise, atol=0.03)
    C = 5
    obs, act = eps[0].obs[None, :C + 1], eps[0].action[None, :C + 1]
    one_step = fit.predict(obs, act, C, 1, samples=4000, rng=np.random.default_rng(0))  # (K, 1, 1, O)
    point = fit.predict(obs, act, C, 1)
    np.testing.assert_allclose(one_step.mean(0), point, atol=0.03)
    np.testing.assert_allclose(np.cov(one_step[:, 0, 0].T), fit.noise_cov, atol=0.03)
    again = fit.predict(obs, act, C, 1, samples=4000, rng=np.random.default_rng(0))
    assert np.array_equal(one_step, again)  # same generator seed, same draws


def test_arx_lag_selection_finds_the_order_of_the_system():
    rng = np.random.default_rng(3)
    As, Bs, c = _linear_system(rng, p=2, q=2)
    eps = _simulate(rng, As, Bs, c, runs=8, T=120)
    lag, scores = select_lags(eps, context=8, horizon=20, ridge=0.0, **IDENTITY)
    assert lag == 2 and scores[1] > 100 * scores[2] and set(scores) == {1, 2, 3, 4}


def test_arx_refuses_what_it_cannot_do():
    eps = [Episode("a", np.zeros((3, O)), np.zeros((3, A)))]
    with pytest.raises(ValueError, match="too short"):
        ARX.fit(eps, p=3, q=3)
    fit = ARX.fit([Episode("b", np.random.default_rng(0).normal(size=(50, O)), np.zeros((50, A)))], p=2, q=2)
    with pytest.raises(ValueError, match="context of at least 2"):
        fit.predict(np.zeros((1, 5, O)), np.zeros((1, 5, A)), 1, 3)


def test_persistence_is_exact_on_constant_runs_and_repeats_the_last_context_step():
    const = np.broadcast_to(np.array([3.0, -1.0, 7.5]), (4, 30, O)).copy()
    pred = persistence(const, context=10, horizon=20)
    assert pred.shape == (4, 20, O)
    assert np.array_equal(pred, const[:, 10:])
    assert metrics.squared_error(pred, const[:, 10:], np.ones(O)).max() == 0.0
    ramp = np.arange(30, dtype=float)[None, :, None] * np.ones((1, 1, O))
    np.testing.assert_array_equal(persistence(ramp, 10, 5)[0, :, 0], [9.0] * 5)


def _gaussian_crps(mu, sigma, y):
    """Closed form (Gneiting and Raftery 2007): sigma (w (2 Phi(w) - 1) + 2 phi(w) - 1 / sqrt(pi))."""
    w = (y - mu) / sigma
    cdf = 0.5 * (1 + np.array([erf(v / sqrt(2)) for v in np.ravel(w)]).reshape(np.shape(w)))
    pdf = np.exp(-w ** 2 / 2) / sqrt(2 * pi)
    return sigma * (w * (2 * cdf - 1) + 2 * pdf - 1 / sqrt(pi))


def test_crps_of_gaussian_samples_matches_the_closed_form():
    rng = np.random.default_rng(4)
    mu = np.array([0.0, 1.0, -2.0, 0.5])
    sigma = np.array([1.0, 0.5, 2.0, 1.0])
    y = np.array([0.0, 0.3, 1.0, 4.0])  # truths in the centre, a little off, far off
    K = 20000
    samples = (mu + sigma * rng.standard_normal((K, 4))).reshape(K, 1, 1, 4)
    got = metrics.crps(samples, y.reshape(1, 1, 4))[0, 0]
    np.testing.assert_allclose(got, _gaussian_crps(mu, sigma, y), rtol=0.02, atol=0.005)
    # the standard-normal CRPS at its mean: (sqrt(2) - 1) / sqrt(pi)
    assert got[0] == pytest.approx((sqrt(2) - 1) / sqrt(pi), rel=0.02)


def test_crps_estimators_equal_the_pairwise_definition():
    rng = np.random.default_rng(5)
    K = 7
    x = rng.normal(size=(K, 2, 3, 4))
    y = rng.normal(size=(2, 3, 4))
    to_truth = np.abs(x - y).mean(0)
    pairs = np.abs(x[:, None] - x[None, :]).sum((0, 1))
    np.testing.assert_allclose(metrics.crps(x, y, fair=False), to_truth - 0.5 * pairs / K ** 2, rtol=1e-12)
    np.testing.assert_allclose(metrics.crps(x, y), to_truth - 0.5 * pairs / (K * (K - 1)), rtol=1e-12)
    np.testing.assert_allclose(metrics.crps(x[:1], y), np.abs(x[0] - y))  # a point: the absolute error


def test_interval_coverage_of_calibrated_and_overconfident_samples():
    rng = np.random.default_rng(6)
    K, N = 1000, 4000
    truth = rng.standard_normal((N, 1, 1))
    calibrated = rng.standard_normal((K, N, 1, 1))
    assert metrics.coverage(calibrated, truth, 0.5).mean() == pytest.approx(0.5, abs=0.025)
    assert metrics.coverage(calibrated, truth, 0.9).mean() == pytest.approx(0.9, abs=0.015)
    # half the spread: the central 50 % interval is |y| < 0.5 * 0.6745, which holds with 2 Phi(0.337) - 1
    narrow = 0.5 * calibrated
    expected = erf(0.5 * 0.6744897501960817 / sqrt(2))
    assert metrics.coverage(narrow, truth, 0.5).mean() == pytest.approx(expected, abs=0.025)
    with pytest.raises(ValueError):
        metrics.coverage(calibrated, truth, 1.0)
    # few samples: still the level for a calibrated model (the interval between sample quantiles of 16 samples
    # would cover 13.5 / 17 = 79 %), and below it for an overconfident one
    few = rng.standard_normal((16, N, 1, 1))
    assert metrics.coverage(few, truth, 0.9).mean() == pytest.approx(0.9, abs=0.01)
    lo, hi = np.quantile(few, [0.05, 0.95], axis=0)
    assert ((truth >= lo) & (truth <= hi)).mean() == pytest.approx(13.5 / 17, abs=0.015)
    assert metrics.coverage(0.5 * few, truth, 0.9).mean() < 0.75
    # ties: a truth equal to every sample lies anywhere in its rank span, level's share of it
    assert metrics.coverage(np.zeros((4, 1, 1, 1)), np.zeros((1, 1, 1)), 0.9).item() == pytest.approx(0.9)


def test_lab_horizon_per_run_means_and_spread():
    assert metrics.lab_horizon(np.array([0.05, 0.08, 0.12, 0.09])) == 3
    assert metrics.lab_horizon(np.array([0.05, 0.08]), threshold=0.1) is None
    assert metrics.lab_horizon(np.array([0.05, np.nan, 0.01])) == 2
    values = np.array([[1.0, 2.0], [3.0, 4.0], [10.0, 20.0], [5.0, 6.0]])
    runs = np.array([7, 7, 3, 3])
    by_run = metrics.per_run(values, runs)
    np.testing.assert_array_equal(by_run, [[2.0, 3.0], [7.5, 13.0]])  # run 7 first: order of appearance
    s = metrics.spread(by_run)
    np.testing.assert_allclose(s["mean"], [4.75, 8.0])
    np.testing.assert_allclose(s["std"], [np.std([2.0, 7.5], ddof=1), np.std([3.0, 13.0], ddof=1)])
    np.testing.assert_allclose(s["median"], [4.75, 8.0])
    np.testing.assert_allclose(s["q05"], [2.0 + 0.05 * 5.5, 3.0 + 0.05 * 10.0])
