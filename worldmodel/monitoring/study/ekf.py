"""An extended Kalman filter on the reactor's own equations: the model-based detectability anchor of the study.

It knows the physics with its nominal parameters (``plants.reactor.cstr``), the instruments (``sensors``) and the
statistics of the unmeasured disturbances (``disturbances``), all from the recording's metadata; it does not know
any run's disturbances, nor its faults. Its normalised innovations, tested with the monitor's CUSUM
(``worldmodel.monitoring.innovation``), are what a detector that knows the plant as its designers do can see.

State (10,), every run filtered at once (N runs of one length):

    x = (Ca, Cb mol/L, T, Tj K, Tf K, Caf mol/L, kf, uf, b0, b1 AU)

    Ca .. Tj   the four-state model, integrated over each sample interval (RK4, ``SUBSTEPS`` steps or more where
               the reaction runs fast) under the
               commanded coolant input a_k (the action), held over [t_k, t_k+1), and the nominal coolant flow
    Tf, Caf    the feed's Ornstein-Uhlenbeck walks around their nominal values (their sigma and tau)
    kf, uf     the k0 and UA multipliers, Ornstein-Uhlenbeck approximations of the catalyst spikes and mixing
               bursts: mean, variance and correlation time of the jump processes (rate x E[depth] x recovery, ...)
    b0, b1     the spectrum baseline's offset and slope walks

    readings   T, Tj; P = P0 T / T0 + p_vap(T); the coolant readings show the input of the interval before (known:
               a_{k-1}, the nominal flow), so they carry no state; absorbance l (eps_A Ca + eps_B Cb) + b0 + b1 x / 2

The prediction's Jacobian is a forward difference of the discretised map; the update is the information form (the
spectrum's 128 readings, diagonal noise, against 10 states). The innovation of reading i at step k is
nu_k,i = (o_k,i - h_i(x_k|k-1)) / sqrt(S_k,ii), S = H P H^T + R; step 0 is NaN (the filter starts there, from the
first readings). Shapes: N runs, T steps, O columns (the model's), n = 10 states.
"""

from __future__ import annotations

import math

import numpy as np

from plants.reactor import cstr, sensors as Sensors
from plants.reactor.recording import config_from_dict

SUBSTEPS = 20
"""RK4 steps per sample interval at least: 0.005 min at the default 0.1 min."""
MAX_SUBSTEPS = 2000
"""At most, in a runaway (``ReactorEKF.substeps``)."""
N_STATE = 10


def _jump_ou(rate_per_min: float, size_max: float, duration_min: float) -> tuple[float, float, float]:
    """(mean, stationary variance, correlation time) of pulses of height size_max U(0.3, 1) arriving at
    ``rate_per_min``, each lasting about ``duration_min``: the Ornstein-Uhlenbeck process with the same first two
    moments and decay."""
    e_u, e_u2 = 0.65, (1 - 0.3 ** 3) / (3 * 0.7)
    return rate_per_min * size_max * e_u * duration_min, rate_per_min * size_max ** 2 * e_u2 * duration_min / 2, \
        duration_min


def _inverse(A: np.ndarray) -> np.ndarray:
    """(N, n, n) inverses of a batch of symmetric matrices; one that is singular or not finite gives NaN."""
    try:
        return np.linalg.inv(A)
    except np.linalg.LinAlgError:
        out = np.full_like(A, np.nan)
        for i, a in enumerate(A):
            try:
                out[i] = np.linalg.inv(a)
            except np.linalg.LinAlgError:
                pass
        return out


class ReactorEKF:
    """The EKF of one reactor campaign (its recording's metadata), for the observation columns ``columns`` (a
    checkpoint's (topic, field, size) triples or ``plants.recording.Columns``)."""

    def __init__(self, metadata: dict, columns):
        from plants.recording import Columns

        cfg = config_from_dict(metadata["config"])
        self.p, self.s, self.d = cfg.plant, cfg.sensors, cfg.disturbances
        if self.p.manipulated != "coolant_inlet" or not self.p.jacket_dynamics:
            raise ValueError("the reactor EKF models a jacketed reactor whose input is the coolant inlet temperature")
        self.dt = cfg.sample_period_min
        fields = dict(Columns.of(columns).fields())
        names = {"T_K", "Tj_K", "P_kPa", "coolant_flow_L_per_min", "coolant_inlet_K"}
        self.col = {n.rsplit("/", 1)[-1]: sl for n, sl in fields.items()}
        missing = (names | {"absorbance"}) - set(self.col)
        if missing:
            raise ValueError(f"the reactor EKF needs the readings {', '.join(sorted(missing))}")
        self.O = max(sl.stop for sl in fields.values())
        self.E = Sensors.absorbance_coefficients(self.s).astype(np.float64)  # (2, W)
        wl = self.s.wavelengths_nm
        self.slope = (wl - wl.mean()) / (wl.max() - wl.min())
        d, dt = self.d, self.dt
        on = 1.0 if d.enabled else 0.0
        k_mean, k_var, k_tau = _jump_ou(d.deactivation_rate_per_min * on, d.deactivation_depth,
                                        d.deactivation_recovery_min)
        u_mean, u_var, u_tau = _jump_ou(d.mixing_rate_per_min * on, d.mixing_UA_gain, max(d.mixing_duration_min, dt))
        self.mean = np.array([np.nan, np.nan, np.nan, np.nan, self.p.Tf_K, self.p.Caf_mol_per_L, 1 - k_mean,
                              1 + u_mean, np.nan, np.nan])
        taus = np.array([np.inf, np.inf, np.inf, np.inf, d.Tf_tau_min, d.Caf_tau_min, k_tau, u_tau, np.inf, np.inf])
        self.decay = np.exp(-dt / taus)  # 1 for the physical states and the walks
        var = np.array([0, 0, 0, 0, on * d.Tf_sigma_K ** 2, on * d.Caf_sigma_mol_per_L ** 2, k_var, u_var, 0, 0])
        walk = self.s.baseline_drift_AU_per_sqrt_min ** 2 * dt
        q = var * (1 - self.decay ** 2)
        q[:4] = [1e-10, 1e-10, 1e-8, 1e-8]  # the integration's own error, a little regularisation
        q[8:] = walk
        self.Q = np.diag(np.maximum(q, 1e-14))
        sig = np.zeros(self.O)
        for name in names:
            sig[self.col[name]] = self.s.sigma(name)
        sig[self.col["absorbance"]] = self.s.spectrum_sigma_AU
        self.R = np.maximum(sig, 1e-9) ** 2

    # --- the model ---------------------------------------------------------------------------------------------
    def _rhs(self, x: np.ndarray, Tc: np.ndarray) -> np.ndarray:
        """d(Ca, Cb, T, Tj)/dt (4, m) of states x (10, m) under coolant inlet Tc (m,): ``cstr.rhs``."""
        return cstr.rhs(x[:4], self.p, Tc, self.p.qc_L_per_min, x[4], x[5], x[6], x[7])

    def substeps(self, x: np.ndarray) -> int:
        """RK4 steps for the next interval: ``SUBSTEPS``, more where the reaction is fast (a runaway: the
        concentration's rate D + k(T) sets the stiffness; RK4 is stable to |lambda| h < 2.78)."""
        p = self.p
        with np.errstate(all="ignore"):
            k = p.k0_per_min * np.abs(x[6]) * np.exp(-p.E_over_R_K / np.clip(x[2], 200.0, None))
            fast = np.nanmax(np.concatenate([[0.0], (p.dilution_per_min + k) * 2.0]))
        return int(min(MAX_SUBSTEPS, max(SUBSTEPS, math.ceil(self.dt * fast / 2.0)))) if math.isfinite(fast) \
            else SUBSTEPS

    def step(self, x: np.ndarray, Tc: np.ndarray, n: int | None = None) -> np.ndarray:
        """The state (10, m) one sample interval on, under Tc (m,) held: RK4 in n steps (None: ``substeps``) for
        the physics, the walks' means."""
        n = self.substeps(x) if n is None else n
        h = self.dt / n
        y = x[:4].copy()
        rest = x[4:]
        for _ in range(n):
            k1 = self._rhs(np.concatenate([y, rest]), Tc)
            k2 = self._rhs(np.concatenate([y + h / 2 * k1, rest]), Tc)
            k3 = self._rhs(np.concatenate([y + h / 2 * k2, rest]), Tc)
            k4 = self._rhs(np.concatenate([y + h * k3, rest]), Tc)
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out = x.copy()
        out[:4] = y
        ou = np.isfinite(self.mean)
        out[ou] = self.mean[ou, None] + self.decay[ou, None] * (x[ou] - self.mean[ou, None])
        return out

    def readings(self, x: np.ndarray) -> np.ndarray:
        """Noise-free state-dependent readings (O, m) of states (10, m); the coolant columns 0 (known inputs)."""
        out = np.zeros((self.O, x.shape[1]))
        out[self.col["T_K"]] = x[2]
        out[self.col["Tj_K"]] = x[3]
        out[self.col["P_kPa"]] = Sensors.headspace_pressure_kPa(x[2], self.s)
        out[self.col["absorbance"]] = self.E.T @ x[:2] + x[8] + 0.5 * self.slope[:, None] * x[9]
        return out

    def _H(self, x: np.ndarray) -> np.ndarray:
        """(N, O, 10) Jacobian of ``readings`` at states x (10, N)."""
        N = x.shape[1]
        H = np.zeros((N, self.O, N_STATE))
        t, j = self.col["T_K"].start, self.col["Tj_K"].start
        H[:, t, 2] = 1.0
        H[:, j, 3] = 1.0
        e = 1e-3
        H[:, self.col["P_kPa"].start, 2] = (Sensors.headspace_pressure_kPa(x[2] + e, self.s)
                                            - Sensors.headspace_pressure_kPa(x[2] - e, self.s)) / (2 * e)
        a = self.col["absorbance"]
        H[:, a, 0] = self.E[0]
        H[:, a, 1] = self.E[1]
        H[:, a, 8] = 1.0
        H[:, a, 9] = 0.5 * self.slope
        return H

    def _F(self, x: np.ndarray, Tc: np.ndarray, nxt: np.ndarray, n: int) -> np.ndarray:
        """(N, 10, 10) forward-difference Jacobian of ``step`` in n RK4 steps at x (10, N), nxt = step(x, Tc, n)."""
        N = x.shape[1]
        eps = np.array([1e-6, 1e-6, 1e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6])
        pert = np.repeat(x[:, None, :], N_STATE, 1)  # (10, 10 perturbed, N)
        pert[np.arange(N_STATE), np.arange(N_STATE)] += eps[:, None]
        moved = self.step(pert.reshape(N_STATE, -1), np.tile(Tc, N_STATE), n).reshape(N_STATE, N_STATE, N)
        return np.transpose((moved - nxt[:, None, :]) / eps[None, :, None], (2, 0, 1))

    # --- the filter --------------------------------------------------------------------------------------------
    def _start(self, o0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x (10, N), P (N, 10, 10)) from the first readings (N, O): T and Tj read, the concentrations and the
        baseline by least squares on the spectrum, the walks at their means."""
        N = len(o0)
        A = np.concatenate([self.E.T, np.ones((self.E.shape[1], 1)), 0.5 * self.slope[:, None]], 1)
        coef = np.linalg.lstsq(A, o0[:, self.col["absorbance"]].T, rcond=None)[0]  # (4, N)
        x = np.empty((N_STATE, N))
        x[0], x[1] = np.clip(coef[0], 0, None), np.clip(coef[1], 0, None)
        x[2], x[3] = o0[:, self.col["T_K"].start], o0[:, self.col["Tj_K"].start]
        x[4:8] = self.mean[4:8, None]
        x[8], x[9] = coef[2], coef[3]
        sd = np.array([0.02, 0.02, 0.1, 0.1, 1.5, 0.03, 0.03, 0.03, 0.003, 0.003])
        return x, np.repeat(np.diag(sd ** 2)[None], N, 0)

    def innovations(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """(N, T, O) normalised innovations of N runs' readings obs (N, T, O) under their actions (N, T, 1)
        (the commanded coolant inlet, K); NaN at step 0, and where the filter's state is no longer finite."""
        with np.errstate(all="ignore"):  # a diverging run's overflow is caught below, per run
            return self._innovations(np.asarray(obs, np.float64), np.asarray(action, np.float64)[..., 0])

    def _innovations(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        N, T, _ = obs.shape
        out = np.full((N, T, self.O), np.nan)
        x, P = self._start(obs[:, 0])
        Rinv = 1.0 / self.R
        flow, inlet = self.col["coolant_flow_L_per_min"], self.col["coolant_inlet_K"]
        for k in range(1, T):
            Tc = action[:, k - 1]
            n = self.substeps(x)
            nxt = self.step(x, Tc, n)
            F = self._F(x, Tc, nxt, n)
            P = F @ P @ np.transpose(F, (0, 2, 1)) + self.Q
            x = nxt
            H = self._H(x)
            pred = self.readings(x).T  # (N, O)
            pred[:, flow] = self.p.qc_L_per_min
            pred[:, inlet] = Tc[:, None]
            resid = obs[:, k] - pred
            S = np.einsum("noi,nij,noj->no", H, P, H) + self.R
            out[:, k] = resid / np.sqrt(S)
            alive = np.isfinite(x).all(0) & np.isfinite(P).all((1, 2))
            ok = alive & np.isfinite(resid).all(1)
            P_post = _inverse(_inverse(P[ok]) + np.einsum("noi,o,noj->nij", H[ok], Rinv, H[ok]))
            gain = np.einsum("nij,noj->nio", P_post, H[ok]) * Rinv  # (n_ok, 10, O)
            x[:, ok] = x[:, ok] + np.einsum("nio,no->in", gain, resid[ok])
            P[ok] = 0.5 * (P_post + np.transpose(P_post, (0, 2, 1)))
            dead = ~(np.isfinite(x).all(0) & np.isfinite(P).all((1, 2)))  # diverged (a runaway past the model's
            x[:, dead], P[dead] = np.nan, np.nan  # reach, say): no innovations from here on
            out[dead, k] = np.nan
        return out

    def run_innovations(self, runs: list[tuple[np.ndarray, np.ndarray]], batch: int = 64) -> list[np.ndarray]:
        """[(T_i, O)] normalised innovations of runs [(obs (T_i, O), action (T_i, 1))], filtered together in
        batches of runs of one length."""
        out: list[np.ndarray | None] = [None] * len(runs)
        by_len: dict[int, list[int]] = {}
        for i, (o, _) in enumerate(runs):
            by_len.setdefault(len(o), []).append(i)
        for idx in by_len.values():
            for b in range(0, len(idx), batch):
                part = idx[b:b + batch]
                nu = self.innovations(np.stack([runs[i][0] for i in part]), np.stack([runs[i][1] for i in part]))
                for j, i in enumerate(part):
                    out[i] = nu[j]
        return out
