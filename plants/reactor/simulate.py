"""Simulate many reactor runs at once: initial states, policies, disturbances, faults, sensors.

Everything random about run ``i`` of a campaign with seed ``s`` is drawn from generators seeded by (s, i) alone,
and each run keeps its own adaptive step size (``plants.reactor.batch_solver``), so a run's arrays are the same
whichever runs share its batch, worker process or shard.

Timing convention, per sample k = 0 .. steps-1 at t_k = k dt: the state x_k and the readings y_k are taken at t_k;
the policy sees y_k and sets the coolant input u_k, held over [t_k, t_k+1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import solve_ivp

from . import cstr, disturbances, faults, policies, sensors
from .batch_solver import integrate_sampled


@dataclass(frozen=True)
class InitialStateConfig:
    """Ranges of the randomised initial state (uniform)."""

    Ca_mol_per_L: tuple[float, float] = (0.6, 0.95)
    """Initial concentration of A, mol/L; Cb starts at Caf - Ca."""
    T_K: tuple[float, float] = (315.0, 340.0)
    """Initial reactor temperature, K."""
    Tj_below_T_K: tuple[float, float] = (5.0, 25.0)
    """How far the jacket starts below the reactor, K."""

    def draw(self, Caf_mol_per_L: float, rng: np.random.Generator) -> np.ndarray:
        """A random initial state (4,): Ca, Cb mol/L, T, Tj K, drawn in that order (Ca, T, then Tj below T);
        Cb = max(Caf - Ca, 0) with the feed concentration ``Caf_mol_per_L``."""
        Ca0 = rng.uniform(*self.Ca_mol_per_L)
        T0 = rng.uniform(*self.T_K)
        Tj0 = T0 - rng.uniform(*self.Tj_below_T_K)
        return np.array([Ca0, max(Caf_mol_per_L - Ca0, 0.0), T0, Tj0])


@dataclass(frozen=True)
class ReactorCampaign:
    """Everything that defines a campaign of reactor runs, except the seed and the number of runs."""

    steps: int = 600
    """Samples per run."""
    sample_period_min: float = 0.1
    """Sample period dt, min."""
    plant: cstr.CSTRParams = field(default_factory=cstr.CSTRParams)
    policy: policies.PolicyConfig = field(default_factory=policies.PolicyConfig)
    disturbances: disturbances.DisturbanceConfig = field(default_factory=disturbances.DisturbanceConfig)
    sensors: sensors.SensorConfig = field(default_factory=sensors.SensorConfig)
    initial: InitialStateConfig = field(default_factory=InitialStateConfig)
    faults: tuple[str, ...] = ()
    """Fault specs applied to every run: 'KIND[:MAGNITUDE][@ONSET_MIN]', or 'random' (one random fault with
    probability ``fault_probability``, else none). Unset magnitudes and onsets are drawn per run."""
    fault_probability: float = 0.5
    """Share of runs that get a fault under 'random'."""
    safety_limit_K: float = 400.0
    """Reactor temperature above which a run is recorded with a runaway event."""
    rtol: float = 1e-8
    """Relative tolerance of the batch integrator (Dormand-Prince 5(4) per run)."""
    atol: tuple[float, float, float, float] = (1e-10, 1e-10, 1e-8, 1e-8)
    """Absolute tolerances for Ca, Cb (mol/L), T, Tj (K)."""

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        if not (math.isfinite(self.sample_period_min) and self.sample_period_min > 0):
            raise ValueError(f"sample period must be positive, got {self.sample_period_min} min")
        if not 0 <= self.fault_probability <= 1:
            raise ValueError(f"fault_probability must be within 0-1, got {self.fault_probability}")
        kinds = [faults.parse(spec)[0] for spec in self.faults if spec not in ("random", "none")]
        if len(set(kinds)) != len(kinds):
            raise ValueError("a run holds at most one fault of each kind: " + ", ".join(kinds))

    @property
    def duration_min(self) -> float:
        return self.steps * self.sample_period_min


@dataclass
class RunPlan:
    """What is random about one run, drawn before integration."""

    index: int
    seed: int
    policy: str
    u_open: np.ndarray
    """(steps,) coolant input of an open-loop policy, or the set-point sequence (K) of 'pi'."""
    faults: tuple[faults.Fault, ...]
    x0: np.ndarray
    """(4,) Ca, Cb mol/L, T, Tj K."""
    disturbances: dict[str, np.ndarray]
    noise: dict[str, np.ndarray]
    """Standardised sensor noise (steps,) per scalar reading, already scaled by its sigma."""
    spectrum_seed: np.random.SeedSequence


@dataclass
class RunResult:
    """One simulated run on the sample grid (steps samples)."""

    plan: RunPlan
    t_min: np.ndarray
    state: dict[str, np.ndarray]
    action: np.ndarray
    events: list[dict]
    integrator_steps: int


def _seeds(seed: int, index: int) -> list[np.random.SeedSequence]:
    return np.random.SeedSequence(seed, spawn_key=(index,)).spawn(4)


def plan(cfg: ReactorCampaign, seed: int, index: int) -> RunPlan:
    """Draw run ``index`` of the campaign with ``seed``."""
    rng, fault_rng, noise_rng = (np.random.default_rng(s) for s in _seeds(seed, index)[:3])
    p, dt, steps = cfg.plant, cfg.sample_period_min, cfg.steps
    kind = cfg.policy.kind if cfg.policy.kind != "mixed" else policies.KINDS[rng.integers(len(policies.KINDS))]
    u_open = policies.open_loop(kind, cfg.policy, p.manipulated, steps, dt, rng)
    x0 = cfg.initial.draw(p.Caf_mol_per_L, rng)
    dist = disturbances.sample(cfg.disturbances, p.Tf_K, p.Caf_mol_per_L, steps, dt, rng)
    schedule = [faults.draw(*faults.parse(spec), duration_min=cfg.duration_min, rng=fault_rng)
                for spec in cfg.faults if spec not in ("random", "none")]
    for spec in cfg.faults:
        if spec == "random" and fault_rng.uniform() < cfg.fault_probability:
            # a random fault of a kind the run does not have yet
            free = [k for k in faults.KINDS if k not in {f.kind for f in schedule}]
            if free:
                schedule.append(faults.draw(free[fault_rng.integers(len(free))], duration_min=cfg.duration_min,
                                             rng=fault_rng))
    noise = {name: cfg.sensors.sigma(name) * noise_rng.standard_normal(steps) for name in sensors.SCALARS}
    return RunPlan(index, seed, kind, u_open, tuple(schedule), x0, dist, noise, _seeds(seed, index)[3])


def _stack(plans: list[RunPlan], get) -> np.ndarray:
    return np.array([get(pl) for pl in plans], dtype=float)


def simulate(cfg: ReactorCampaign, seed: int, indices, integrator: str = "batch", rtol: float | None = None,
             atol=None, method: str = "Radau", poll=None) -> list[RunResult]:
    """Simulate runs ``indices`` of a campaign together.

    integrator: 'batch' (vectorised, per-run adaptive steps) or 'solve_ivp' (a plain loop of per-run, per-interval
    ``solve_ivp`` calls with ``method``; the reference and the speed baseline). rtol/atol default to the config's.
    poll: optional callable, called whenever runs reach a sample; whatever it raises ends the simulation (a worker
    told to stop).
    """
    plans = [plan(cfg, seed, int(i)) for i in indices]
    p, dt, K, N = cfg.plant, cfg.sample_period_min, cfg.steps, len(plans)
    rtol = cfg.rtol if rtol is None else rtol
    atol = np.asarray(cfg.atol if atol is None else atol, dtype=float)
    dist = {k: _stack(plans, lambda pl, k=k: pl.disturbances[k]) for k in plans[0].disturbances}
    u_open = _stack(plans, lambda pl: pl.u_open)
    is_pi = np.array([pl.policy == "pi" for pl in plans])
    fault_arrays = {}
    for kind in faults.KINDS:
        fault_arrays[kind] = (_stack(plans, lambda pl: faults.onset(pl.faults, kind)),
                              _stack(plans, lambda pl: faults.magnitude(pl.faults, kind)))
    t0_cat, lam_cat = fault_arrays["catalyst_decay"]
    t0_foul, lam_foul = fault_arrays["fouling"]
    t0_cool, dT_cool = fault_arrays["cooling_failure"]
    t0_stuck, _ = fault_arrays["stuck_valve"]
    decays = bool(np.any(lam_cat) or np.any(lam_foul))
    has_stuck, has_cooling_failure = bool(np.isfinite(t0_stuck).any()), bool(np.isfinite(t0_cool).any())
    noise_T = _stack(plans, lambda pl: pl.noise["T_K"])
    t_grid = np.arange(K) * dt
    offset_T = _stack(plans, lambda pl: faults.sensor_offset(pl.faults, "T_K", t_grid))
    low, high = policies.input_range(cfg.policy, p.manipulated)
    pi = policies.PIBank(cfg.policy, p.manipulated, np.full(N, (low + high) / 2), dt)

    X = np.empty((N, K + 1, 4))
    U_cmd, Tc_act, qc_act = np.empty((N, K)), np.empty((N, K)), np.empty((N, K))
    inputs = np.empty((6, N))  # Tc_in, qc, Tf, Caf, k_factor, UA_factor over each run's current interval
    feed = np.stack([dist["Tf_K"], dist["Caf_mol_per_L"], dist["k_factor"], dist["UA_factor"]], axis=2)  # (N, K, 4)
    stuck = np.full(N, np.nan)

    def on_sample(idx, kk, xs):
        """Runs idx reached sample kk: record, measure, choose the coolant input for interval kk."""
        if poll is not None:
            poll()
        X[idx, kk] = xs.T
        live = kk < K
        idx, kk, xs = idx[live], kk[live], xs[:, live]
        if idx.size == 0:
            return
        t = kk * dt
        u = u_open[idx, kk]
        pi_runs = is_pi[idx]
        if pi_runs.any():
            T_meas = xs[2, pi_runs] + noise_T[idx[pi_runs], kk[pi_runs]] + offset_T[idx[pi_runs], kk[pi_runs]]
            u = u.copy()
            u[pi_runs] = pi(idx[pi_runs], T_meas, u_open[idx[pi_runs], kk[pi_runs]])
        u_act = u
        if has_stuck:
            onset_now = (t >= t0_stuck[idx]) & np.isnan(stuck[idx])
            stuck[idx[onset_now]] = u[onset_now]
            u_act = np.where(np.isnan(stuck[idx]), u, stuck[idx])
        Tc, qc = (u_act, p.qc_L_per_min) if p.manipulated == "coolant_inlet" else (p.Tc_in_K, u_act)
        if has_cooling_failure:
            Tc = Tc + np.where(t >= t0_cool[idx], dT_cool[idx], 0.0)
        U_cmd[idx, kk], Tc_act[idx, kk], qc_act[idx, kk] = u, Tc, qc
        inputs[0, idx], inputs[1, idx] = Tc, qc
        inputs[2:, idx] = feed[idx, kk].T
        cache["idx"] = None

    cache = {"idx": None, "rhs": None}

    def f(tt, xs, idx):
        if cache["idx"] is not idx:  # fold each run's inputs once per solver iteration, not once per stage
            cache["idx"], cache["rhs"] = idx, cstr.FoldedRhs(p, *inputs[:, idx])
        if decays:
            return cache["rhs"](xs, np.exp(-lam_cat[idx] * np.maximum(tt - t0_cat[idx], 0.0)),
                                np.exp(-lam_foul[idx] * np.maximum(tt - t0_foul[idx], 0.0)))
        return cache["rhs"](xs)

    x0 = np.stack([pl.x0 for pl in plans], axis=1)
    if integrator == "batch":
        n_steps = integrate_sampled(f, x0, dt, K, rtol, atol, on_sample)
    elif integrator == "solve_ivp":
        n_steps = _integrate_loop(f, x0, dt, K, rtol, atol, on_sample, method)
    else:
        raise ValueError(f"unknown integrator {integrator!r}")
    if not p.jacket_dynamics:
        X[:, :K, 3] = Tc_act  # an ideal jacket sits at the coolant temperature
    return [_result(cfg, pl, X[j, :K], U_cmd[j], Tc_act[j], qc_act[j], {k: v[j] for k, v in dist.items()},
                    int(n_steps[j])) for j, pl in enumerate(plans)]


def _result(cfg: ReactorCampaign, pl: RunPlan, X, u_cmd, Tc_act, qc_act, dist, n_steps) -> RunResult:
    dt, K = cfg.sample_period_min, cfg.steps
    t = np.arange(K) * dt
    state = {
        "Ca_mol_per_L": X[:, 0], "Cb_mol_per_L": X[:, 1], "T_K": X[:, 2], "Tj_K": X[:, 3],
        "Tf_K": dist["Tf_K"], "Caf_mol_per_L": dist["Caf_mol_per_L"],
        "k_factor": dist["k_factor"] * faults.rate_factor(pl.faults, "catalyst_decay", t),
        "UA_factor": dist["UA_factor"] * faults.rate_factor(pl.faults, "fouling", t),
        "coolant_inlet_K": Tc_act, "coolant_flow_L_per_min": qc_act,
    }
    events = [{"kind": "fault", "name": f.kind, "t_min": f.onset_min, "magnitude": f.magnitude, "unit": f.unit,
               "target": f.sensor if f.kind in faults.SENSOR_FAULTS else ""} for f in pl.faults]
    over = np.nonzero(X[:, 2] > cfg.safety_limit_K)[0]
    if over.size:
        events.append({"kind": "runaway", "name": "runaway", "t_min": float(t[over[0]]),
                       "magnitude": float(X[over[0], 2]), "unit": "K", "target": "T_K"})
    events.sort(key=lambda e: e["t_min"])
    return RunResult(pl, t, state, u_cmd, events, n_steps)


def measure(cfg: ReactorCampaign, run: RunResult) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The instruments' view of a run: scalar readings {name: (steps,)} and the absorbance (steps, n_wavelengths).

    Noise and sensor faults included; the spectrum's noise comes from the run's own generator (same seed, same
    spectrum), so call this once per run.
    """
    pl = run.plan
    clean = sensors.true_scalars(run.state, cfg.sensors)
    readings = {name: clean[name] + pl.noise[name] + faults.sensor_offset(pl.faults, name, run.t_min)
                for name in sensors.SCALARS}
    spectrum = sensors.spectrum(run.state["Ca_mol_per_L"], run.state["Cb_mol_per_L"], cfg.sensors,
                                cfg.sample_period_min, np.random.default_rng(pl.spectrum_seed))
    return readings, spectrum


def _integrate_loop(f, x0, dt, steps, rtol, atol, on_sample, method) -> np.ndarray:
    """The plain way: for each run, for each sample interval, one ``solve_ivp`` call. Reference and baseline."""
    n = x0.shape[1]
    taken = np.zeros(n, dtype=np.int64)
    for j in range(n):
        idx = np.array([j])
        x = x0[:, j].copy()
        on_sample(idx, np.array([0]), x[:, None])
        for k in range(steps):
            sol = solve_ivp(lambda tt, y: f(np.array([tt]), y[:, None], idx)[:, 0], (k * dt, (k + 1) * dt), x,
                            method=method, rtol=rtol, atol=atol)
            if not sol.success:
                raise RuntimeError(f"solve_ivp failed for run {j} at t = {k * dt} min: {sol.message}")
            x = sol.y[:, -1]
            taken[j] += sol.t.size - 1
            on_sample(idx, np.array([k + 1]), x[:, None])
    return taken
