"""The jacketed stirred-tank reactor (``plants.reactor.cstr``) as a Gymnasium environment, id ``plants/CSTR-v0``.

    import gymnasium, plants.reactor.gym_env
    env = gymnasium.make("plants/CSTR-v0")          # or gymnasium.make("plants.reactor.gym_env:plants/CSTR-v0")

Action: Box(1,) float32, the manipulated coolant variable (``CSTRParams.manipulated``): coolant inlet temperature
in K (default, range 280-300 K) or coolant flow in L/min (20-200), the range of
``plants.reactor.policies.DEFAULT_RANGE``; out-of-range actions are clipped. It is held over one sample period
(default 0.1 min) of the four-state model, integrated by ``plants.reactor.batch_solver.integrate_sampled``
(Dormand-Prince 5(4), rtol 1e-8).

Observation: Box float32, the instruments' readings at the end of the step (``plants.reactor.sensors``), Gaussian noise
included:

    [0] T_K  reactor temperature, K          [3] coolant_flow_L_per_min  coolant flow delivered, L/min
    [1] Tj_K jacket temperature, K           [4] coolant_inlet_K         coolant inlet temperature, K
    [2] P_kPa headspace pressure, kPa
    [5:5+n_wavelengths] absorbance, AU (only with ``include_spectrum``): Beer-Lambert on A and B, plus a baseline
        whose offset and slope drift as random walks, plus white noise.

At reset the coolant channels read the nominal input (``CSTRParams.Tc_in_K`` / ``qc_L_per_min``). The box's
bounds are far outside anything the physics reaches (the adiabatic limit is below ~600 K); readings are clipped
into it, and a non-finite state raises RuntimeError instead of returning NaN.

Reward: -((T_measured - setpoint_K) / 10)^2, minus 10 if the true reactor temperature at the end of the step is
above ``safety_limit_K`` (a runaway step). Episodes truncate after ``max_steps`` steps and terminate on a runaway
only with ``terminate_on_runaway``. ``info``: the true state (Ca_mol_per_L, Cb_mol_per_L, T_K, Tj_K), ``runaway``,
``t_min`` and the coolant input actually applied (``action``, after clipping; the nominal input at reset).

The initial state is drawn at reset within the ranges of ``initial`` (``plants.reactor.simulate.InitialStateConfig``,
those of a campaign run). Everything random (initial state, disturbance sequences drawn for ``max_steps`` at reset,
sensor noise, spectrum baseline) comes from ``self.np_random``: the same seed and actions give the same episode.
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces

from . import cstr, disturbances, policies
from .batch_solver import integrate_sampled
from .disturbances import DisturbanceConfig
from .sensors import SCALARS, SensorConfig, absorbance_coefficients, baseline, headspace_pressure_kPa
from .simulate import InitialStateConfig

ENV_ID = "plants/CSTR-v0"
_ATOL = (1e-10, 1e-10, 1e-8, 1e-8)
# per scalar channel: (low, high) of the observation box, units of plants.reactor.sensors.SCALARS
_SCALAR_BOUNDS = {"T_K": (0.0, 2000.0), "Tj_K": (0.0, 2000.0), "P_kPa": (0.0, 1e7),
                  "coolant_flow_L_per_min": (-1e4, 1e4), "coolant_inlet_K": (0.0, 2000.0)}
_ABSORBANCE_BOUND_AU = 100.0


class CSTREnv(gymnasium.Env):
    """Jacketed CSTR (A -> B, exothermic) with noisy instruments; one step = one sample period."""

    metadata = {"render_modes": ["ansi"], "render_fps": 10}

    def __init__(self, params: cstr.CSTRParams | None = None, sample_period_min: float = 0.1, max_steps: int = 600,
                 setpoint_K: float = 350.0, safety_limit_K: float = 400.0,
                 disturbances: DisturbanceConfig | None = None, sensors: SensorConfig | None = None,
                 include_spectrum: bool = True, terminate_on_runaway: bool = False, render_mode: str | None = None,
                 initial: InitialStateConfig | None = None):
        if not sample_period_min > 0:
            raise ValueError(f"sample_period_min must be positive, got {sample_period_min}")
        if int(max_steps) < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.params = cstr.CSTRParams() if params is None else params
        self.dt, self.max_steps = float(sample_period_min), int(max_steps)
        self.setpoint_K, self.safety_limit_K = float(setpoint_K), float(safety_limit_K)
        self.disturbance_cfg = DisturbanceConfig() if disturbances is None else disturbances
        self.sensor_cfg = SensorConfig() if sensors is None else sensors
        self.initial_cfg = InitialStateConfig() if initial is None else initial
        self.include_spectrum, self.terminate_on_runaway = bool(include_spectrum), bool(terminate_on_runaway)
        self.render_mode = render_mode

        self.u_low, self.u_high = policies.DEFAULT_RANGE[self.params.manipulated]
        self.action_space = spaces.Box(np.float32(self.u_low), np.float32(self.u_high), shape=(1,), dtype=np.float32)
        n_wl = self.sensor_cfg.n_wavelengths if self.include_spectrum else 0
        low = [_SCALAR_BOUNDS[name][0] for name in SCALARS] + [-_ABSORBANCE_BOUND_AU] * n_wl
        high = [_SCALAR_BOUNDS[name][1] for name in SCALARS] + [_ABSORBANCE_BOUND_AU] * n_wl
        self.observation_space = spaces.Box(np.array(low, np.float32), np.array(high, np.float32), dtype=np.float32)

        self._eps = absorbance_coefficients(self.sensor_cfg)  # (2, n_wavelengths) AU per mol/L
        self._sigmas = np.array([self.sensor_cfg.sigma(name) for name in SCALARS])
        self._x = np.zeros(4)  # Ca, Cb mol/L, T, Tj K
        self._k, self._u, self._walk, self._runaway = 0, self.params.Tc_in_K, np.zeros(2), False
        self.disturbance_sequences: dict[str, np.ndarray] = {}
        """Tf_K, Caf_mol_per_L, k_factor, UA_factor, each (max_steps,), held over step k; drawn at reset."""
        self._coolant = (self.params.Tc_in_K, self.params.qc_L_per_min)

    # -- Gymnasium API --------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Draw the initial state (``InitialStateConfig.draw``, as ``plants.reactor.simulate.plan`` does) and the
        disturbances; returns (obs, info)."""
        super().reset(seed=seed)
        rng, p = self.np_random, self.params
        self._coolant = (p.Tc_in_K, p.qc_L_per_min)
        self._x = self.initial_cfg.draw(p.Caf_mol_per_L, rng)
        if not p.jacket_dynamics:
            self._x[3] = p.Tc_in_K  # an ideal jacket sits at the coolant temperature
        self.disturbance_sequences = disturbances.sample(self.disturbance_cfg, p.Tf_K, p.Caf_mol_per_L,
                                                         self.max_steps, self.dt, rng)
        self._k, self._walk = 0, np.zeros(2)
        self._u = p.Tc_in_K if p.manipulated == "coolant_inlet" else p.qc_L_per_min
        self._runaway = bool(self._x[2] > self.safety_limit_K)
        obs = self._observe()
        return obs, self._info()

    def step(self, action):
        """Hold the clipped coolant input for one sample period; returns (obs, reward, terminated, truncated, info)."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.size != 1 or not np.isfinite(a[0]):
            raise ValueError(f"action must be one finite number, got {action!r}")
        u = float(np.clip(a[0], self.u_low, self.u_high))
        p = self.params
        Tc, qc = (u, p.qc_L_per_min) if p.manipulated == "coolant_inlet" else (p.Tc_in_K, u)
        j = min(self._k, self.max_steps - 1)  # disturbances hold their last value if stepped past max_steps
        d = self.disturbance_sequences
        Tf, Caf, kf, uaf = (float(d[key][j]) for key in ("Tf_K", "Caf_mol_per_L", "k_factor", "UA_factor"))
        end = {}

        def f(t, x, idx):
            return cstr.rhs(x, p, Tc, qc, Tf, Caf, kf, uaf)

        def on_sample(idx, k, x):
            if k[0] == 1:
                end["x"] = x[:, 0]

        integrate_sampled(f, self._x[:, None], self.dt, 1, cstr.RTOL, _ATOL, on_sample)
        x = np.array(end["x"], dtype=float)
        if not p.jacket_dynamics:
            x[3] = Tc  # an ideal jacket sits at the coolant temperature
        if not np.all(np.isfinite(x)):
            raise RuntimeError(f"integration produced a non-finite state {x} at step {self._k}")
        self._x, self._u, self._coolant, self._k = x, u, (Tc, qc), self._k + 1
        self._runaway = bool(x[2] > self.safety_limit_K)
        obs = self._observe()
        reward = -((float(obs[0]) - self.setpoint_K) / 10.0) ** 2 - (10.0 if self._runaway else 0.0)
        terminated = self._runaway and self.terminate_on_runaway
        truncated = self._k >= self.max_steps
        return obs, float(reward), bool(terminated), bool(truncated), self._info()

    def render(self):
        """'ansi': one line of text with time, true temperatures and concentrations; None otherwise."""
        if self.render_mode != "ansi":
            return None
        Ca, Cb, T, Tj = self._x
        return (f"t={self._k * self.dt:7.2f} min  T={T:7.2f} K  Tj={Tj:7.2f} K  Ca={Ca:.4f}  Cb={Cb:.4f} mol/L  "
                f"u={self._u:.2f}{'  RUNAWAY' if self._runaway else ''}")

    # -- helpers ---------------------------------------------------------------------------------------------------
    def _observe(self) -> np.ndarray:
        """Readings at the current sample: (5,) scalars then (n_wavelengths,) absorbance, float32, in the box."""
        rng, cfg = self.np_random, self.sensor_cfg
        Ca, Cb, T, Tj = self._x
        Tc, qc = self._coolant
        clean = np.array([T, Tj, float(headspace_pressure_kPa(T, cfg)), qc, Tc])
        parts = [clean + self._sigmas * rng.standard_normal(5)]
        if self.include_spectrum:
            # same model as plants.reactor.sensors.spectrum, one sample at a time: the baseline walk steps once per
            # sample
            self._walk = self._walk + rng.standard_normal(2) * cfg.baseline_drift_AU_per_sqrt_min * np.sqrt(self.dt)
            absorbance = rng.standard_normal(self._eps.shape[1], dtype=np.float32) * np.float32(cfg.spectrum_sigma_AU)
            absorbance += np.array([Ca, Cb], dtype=np.float32) @ self._eps + baseline(self._walk, cfg.wavelengths_nm)
            parts.append(absorbance)
        obs = np.nan_to_num(np.concatenate(parts).astype(np.float32), nan=0.0)
        return np.clip(obs, self.observation_space.low, self.observation_space.high)

    def _info(self) -> dict:
        Ca, Cb, T, Tj = (float(v) for v in self._x)
        return {"Ca_mol_per_L": Ca, "Cb_mol_per_L": Cb, "T_K": T, "Tj_K": Tj, "runaway": self._runaway,
                "t_min": self._k * self.dt, "action": self._u}


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="plants.reactor.gym_env:CSTREnv", max_episode_steps=None)
