"""The Gymnasium environment around the jacketed CSTR: API conformance, seeding, physics, sensors, registration."""

import importlib
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy.integrate import solve_ivp

import plants.reactor.gym_env
from plants.reactor import cstr, sensors
from plants.reactor.cstr import CSTRParams
from plants.reactor.disturbances import DisturbanceConfig
from plants.reactor.gym_env import ENV_ID, CSTREnv

QUIET = sensors.SensorConfig(T_sigma_K=0.0, Tj_sigma_K=0.0, P_sigma_kPa=0.0, flow_sigma_L_per_min=0.0,
                             coolant_inlet_sigma_K=0.0, spectrum_sigma_AU=0.0, baseline_drift_AU_per_sqrt_min=0.0)
"""Noise-free instruments."""
NO_DIST = DisturbanceConfig(enabled=False)


def run(env, actions, seed):
    obs, info = env.reset(seed=seed)
    out, infos, rewards, flags = [obs], [info], [], []
    for a in actions:
        obs, r, term, trunc, info = env.step(np.array([a], dtype=np.float32))
        out.append(obs), infos.append(info), rewards.append(r), flags.append((term, trunc))
        if term or trunc:
            break
    return np.array(out), infos, np.array(rewards), flags


def test_check_env_passes():
    env = gymnasium.make(ENV_ID, max_steps=40)  # made through the registry: has a spec, so render modes get tested
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # only advice, e.g. "use a normalised Box action space"
        check_env(env.unwrapped)
    assert env.observation_space.shape == (5 + sensors.SensorConfig().n_wavelengths,)
    assert env.observation_space.dtype == np.float32 and env.action_space.shape == (1,)


def test_same_seed_same_episode_different_seed_different():
    actions = np.random.default_rng(0).uniform(280.0, 300.0, 30)
    env = CSTREnv(max_steps=30)
    a, info_a, r_a, _ = run(env, actions, seed=7)
    b, info_b, r_b, _ = run(CSTREnv(max_steps=30), actions, seed=7)
    c, _, _, _ = run(env, actions, seed=8)
    assert a.shape == (31, 133)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(r_a, r_b)
    assert [i["T_K"] for i in info_a] == [i["T_K"] for i in info_b]
    assert not np.allclose(a, c)
    assert not np.allclose(a[:, 5:], c[:, 5:])  # the spectrum too, not only the scalars


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cold_coolant_keeps_low_branch(seed):
    # 280 K settles at ~306 K from any initial state (seed 1 starts hot, at 338.8 K, and ignites transiently first)
    env = CSTREnv(max_steps=300, disturbances=NO_DIST, sensors=QUIET, include_spectrum=False)
    obs, infos, _, flags = run(env, [280.0] * 300, seed)
    assert len(infos) == 301 and flags[-1] == (False, True)
    assert infos[-1]["T_K"] < 340.0
    assert abs(obs[-1, 0] - infos[-1]["T_K"]) < 1e-3  # noise-free thermocouple reads the true temperature
    assert all(i["Ca_mol_per_L"] > 0.5 for i in infos[-50:])  # low conversion: little A consumed


@pytest.mark.parametrize("seed", [0, 2])
def test_warm_coolant_ignites(seed):
    # 300 K ignites from these cold starts (321.7 K, 322.5 K): peaks ~455-460 K, settles on the upper branch ~383 K
    env = CSTREnv(max_steps=300, disturbances=NO_DIST, sensors=QUIET, include_spectrum=False)
    _, infos, _, _ = run(env, [300.0] * 300, seed)
    T = np.array([i["T_K"] for i in infos])
    assert T[0] < 340.0 and T.max() > 370.0
    assert infos[-1]["T_K"] > 370.0 and infos[-1]["Ca_mol_per_L"] < 0.2


def test_runaway_observation_finite_in_space_and_penalised():
    env = CSTREnv(max_steps=300)  # disturbances, noise and spectrum on
    obs, infos, rewards, flags = run(env, [300.0] * 300, seed=1)  # starts at 338.8 K, peaks ~480 K
    runaway = np.array([i["runaway"] for i in infos[1:]])
    T = np.array([i["T_K"] for i in infos[1:]])
    assert runaway.any() and T.max() > 400.0
    assert np.all(np.isfinite(obs)) and all(env.observation_space.contains(o) for o in obs)
    np.testing.assert_allclose(obs[1:, 0], T, atol=1.0)  # readings follow the runaway, not clipped at a bound
    expected = -((obs[1:, 0].astype(float) - 350.0) / 10.0) ** 2 - 10.0 * runaway
    np.testing.assert_allclose(rewards, expected, rtol=1e-6)
    assert not any(term for term, _ in flags)

    env = CSTREnv(max_steps=300, terminate_on_runaway=True)
    _, infos, _, flags = run(env, [300.0] * 300, seed=1)
    assert flags[-1] == (True, False) and infos[-1]["runaway"] and len(infos) == 1 + np.argmax(runaway) + 1


def test_steps_integrate_the_disturbed_four_state_model():
    # each step against an independent reference: Radau on plants.reactor.cstr.rhs with that step's disturbances
    env = CSTREnv(max_steps=60, include_spectrum=False, disturbances=DisturbanceConfig(mixing_rate_per_min=1.0))
    actions = np.random.default_rng(1).uniform(280.0, 300.0, 60)
    _, infos, _, _ = run(env, actions, seed=4)
    d, p = env.disturbance_sequences, env.params
    assert d["Tf_K"].shape == (60,) and d["Tf_K"].std() > 0 and d["UA_factor"].max() > 1.0
    keys = ("Ca_mol_per_L", "Cb_mol_per_L", "T_K", "Tj_K")
    for k, u in enumerate(actions):
        x0 = [infos[k][key] for key in keys]
        args = (p, u, p.qc_L_per_min, d["Tf_K"][k], d["Caf_mol_per_L"][k], d["k_factor"][k], d["UA_factor"][k])
        sol = solve_ivp(lambda t, x: cstr.rhs(x, *args), (0.0, env.dt), x0, method="Radau", rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose([infos[k + 1][key] for key in keys], sol.y[:, -1], rtol=1e-6, atol=1e-8)


def test_action_clipping():
    env = CSTREnv(max_steps=5, disturbances=NO_DIST, sensors=QUIET)
    hot, info_hot, _, _ = run(env, [1000.0] * 5, seed=3)
    top, _, _, _ = run(env, [300.0] * 5, seed=3)
    cold, info_cold, _, _ = run(env, [-50.0] * 5, seed=3)
    bottom, _, _, _ = run(env, [280.0] * 5, seed=3)
    np.testing.assert_array_equal(hot, top)
    np.testing.assert_array_equal(cold, bottom)
    assert np.all(hot[1:, 4] == 300.0) and np.all(cold[1:, 4] == 280.0)  # coolant inlet reading
    assert info_hot[-1]["action"] == 300.0 and info_cold[-1]["action"] == 280.0
    assert not np.allclose(hot, cold)
    flow = CSTREnv(params=CSTRParams(manipulated="coolant_flow"), max_steps=3, sensors=QUIET, include_spectrum=False)
    obs, info, _, _ = run(flow, [1e4] * 3, seed=0)
    assert flow.action_space.high[0] == 200.0 and np.all(obs[1:, 3] == 200.0) and np.all(obs[1:, 4] == 295.0)
    with pytest.raises(ValueError):
        env.step(np.array([np.nan], dtype=np.float32))


def test_scalar_noise_levels_and_seeding():
    cfg = sensors.SensorConfig()
    residuals = []
    for seed in (0, 1):
        env = CSTREnv(max_steps=400, disturbances=NO_DIST, include_spectrum=False)
        obs, infos, _, _ = run(env, [285.0] * 400, seed)
        T = np.array([i["T_K"] for i in infos])
        clean = np.stack([T, [i["Tj_K"] for i in infos], sensors.headspace_pressure_kPa(T, cfg),
                          np.full(T.size, 100.0), np.r_[295.0, np.full(T.size - 1, 285.0)]], axis=1)
        residuals.append(obs - clean)
        sigma = np.array([cfg.sigma(name) for name in sensors.SCALARS])
        ratio = residuals[-1].std(axis=0) / sigma
        assert np.all(np.abs(ratio - 1.0) < 0.2), ratio  # white noise at each channel's sigma, unbiased
        assert np.all(np.abs(residuals[-1].mean(axis=0)) < 0.25 * sigma)
    assert np.abs(np.corrcoef(residuals[0][:, 0], residuals[1][:, 0])[0, 1]) < 0.3  # independent noise per seed


def test_spectrum_beer_lambert_and_baseline_walk():
    drift = 0.002
    cfg = sensors.SensorConfig(spectrum_sigma_AU=0.0, baseline_drift_AU_per_sqrt_min=drift)
    env = CSTREnv(max_steps=400, disturbances=NO_DIST, sensors=cfg)
    obs, infos, _, _ = run(env, [290.0] * 400, seed=5)
    eps_A, eps_B = sensors.absorptivities(cfg.wavelengths_nm)
    Ca = np.array([i["Ca_mol_per_L"] for i in infos])
    Cb = np.array([i["Cb_mol_per_L"] for i in infos])
    residual = obs[:, 5:] - cfg.path_length_cm * (Ca[:, None] * eps_A + Cb[:, None] * eps_B)
    wl = cfg.wavelengths_nm
    design = np.stack([np.ones_like(wl), (wl - wl.mean()) / (wl.max() - wl.min())], axis=1)
    coef, *_ = np.linalg.lstsq(design, residual.T.astype(float), rcond=None)  # baseline = offset + slope * x
    assert np.abs(residual - (design @ coef).T).max() < 1e-5
    increments = np.diff(np.concatenate([np.zeros((2, 1)), coef], axis=1), axis=1)  # walk starts from 0
    ratio = increments.std(axis=1) / (drift * np.sqrt(env.dt) * np.array([1.0, 0.5]))
    assert np.all(np.abs(ratio - 1.0) < 0.2), ratio
    # what remains is the noise-free Beer-Lambert absorbance of plants.reactor.sensors.spectrum for the same concentrations
    clean = sensors.spectrum(Ca, Cb, QUIET, env.dt, np.random.default_rng(0))
    np.testing.assert_allclose(obs[:, 5:] - (design @ coef).T, clean, atol=1e-5)


def test_registered_and_made_both_ways():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        importlib.reload(plants.reactor.gym_env)  # re-registration is guarded: no error, and no "Overriding environment"
    assert not [w for w in caught if "Overriding" in str(w.message)]
    assert ENV_ID in gymnasium.registry
    for env_id in (ENV_ID, "plants.reactor.gym_env:plants/CSTR-v0"):
        env = gymnasium.make(env_id, include_spectrum=False)
        obs, info = env.reset(seed=0)
        assert obs.shape == (5,) and set(info) >= {"Ca_mol_per_L", "Cb_mol_per_L", "T_K", "Tj_K", "runaway"}
        obs, reward, term, trunc, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs) and np.isfinite(reward)
        env.close()
