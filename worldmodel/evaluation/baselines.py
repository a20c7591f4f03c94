"""Baselines for open-loop prediction, fitted on the training runs only and rolled out like the world model.

- Persistence: every imagined step repeats the last observed one, y_hat_{C+k} = y_{C-1}.
- ARX(p, q), linear autoregression with exogenous (control) inputs, on normalised data:

      y_t = sum_{i=1..p} A_i y_{t-i} + sum_{j=1..q} B_j u_{t-j} + c + e_t,    e_t ~ N(0, Sigma)

  y (O,) observations and u (A,) actions, both standardised with the training split's mean and std. The
  coefficients come from ridge-regularised least squares (numpy lstsq) over every step of every training run,
  Sigma is the covariance of the one-step residuals. Rolled out open-loop after a context of C steps, step t
  uses the recorded actions u_{t-1} .. u_{t-q} (the world model's alignment: imagining C .. C+H-1 uses
  a_{C-1} .. a_{C+H-2}) and its own earlier predictions for y_{t-i} past the context. The point prediction is
  the noise-free rollout (the mean of the linear-Gaussian model); samples add e_t ~ N(0, Sigma) at every step.

Shapes: N windows, T steps, O observation and A action dimensions, H horizon, K samples.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from worldmodel.data.loader import Episode
from .openloop import window_arrays, windows


def persistence(obs: np.ndarray, context: int, horizon: int) -> np.ndarray:
    """The last context observation, repeated: obs (N, >= C, O) -> (N, H, O), same units."""
    return np.repeat(obs[:, context - 1:context], horizon, axis=1)


def _regressors(y: np.ndarray, u: np.ndarray, p: int, q: int) -> np.ndarray:
    """Rows x_t = [y_{t-1} .. y_{t-p}, u_{t-1} .. u_{t-q}, 1] for t = max(p, q) .. T-1: y (T, O), u (T, A)
    -> (T - max(p, q), p O + q A + 1)."""
    m, T = max(p, q), len(y)
    cols = [y[m - i:T - i] for i in range(1, p + 1)] + [u[m - j:T - j] for j in range(1, q + 1)]
    return np.concatenate(cols + [np.ones((T - m, 1))], 1)


@dataclass
class ARX:
    """A fitted ARX(p, q) model; ``theta`` maps a regressor row to y_t, all in normalised units."""

    p: int
    q: int
    ridge: float
    theta: np.ndarray
    """(p O + q A + 1, O): y_t = x_t @ theta, with x_t as in :func:`_regressors`."""
    obs_mean: np.ndarray
    obs_std: np.ndarray
    act_mean: np.ndarray
    act_std: np.ndarray
    noise_cov: np.ndarray
    """(O, O) covariance of the one-step residuals, normalised units."""
    rows: int
    """Training rows (steps) the fit used."""
    noise_factor: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        w, v = np.linalg.eigh(self.noise_cov)
        self.noise_factor = v * np.sqrt(np.clip(w, 0, None))  # noise_factor @ noise_factor.T == noise_cov

    @classmethod
    def fit(cls, episodes: list[Episode], p: int = 2, q: int = 2, ridge: float = 1e-4,
            obs_mean=None, obs_std=None, act_mean=None, act_std=None) -> "ARX":
        """Least squares over every step t >= max(p, q) of every run in ``episodes`` (the training runs).

        ridge: the penalty lambda = ridge * rows on every coefficient but the bias c (the regressors are
        standardised, so ridge is relative to their unit variance); 0 gives plain (minimum-norm) least squares.
        Normalisation statistics default to the runs' own mean and std.
        """
        if p < 1 or q < 0:
            raise ValueError(f"ARX lags must be p >= 1 and q >= 0, got p={p}, q={q}")
        if ridge < 0:
            raise ValueError(f"ARX ridge must be >= 0, got {ridge}")
        usable = [ep for ep in episodes if len(ep) > max(p, q)]
        if not usable:
            raise ValueError(f"no training run is longer than {max(p, q)} steps: too short for ARX({p}, {q})")
        obs_all = np.concatenate([ep.obs for ep in usable]).astype(np.float64)
        act_all = np.concatenate([ep.action for ep in usable]).astype(np.float64)
        obs_mean = obs_all.mean(0) if obs_mean is None else np.asarray(obs_mean, np.float64)
        obs_std = _safe_std(obs_all) if obs_std is None else np.asarray(obs_std, np.float64)
        act_mean = act_all.mean(0) if act_mean is None else np.asarray(act_mean, np.float64)
        act_std = _safe_std(act_all) if act_std is None else np.asarray(act_std, np.float64)
        X, Y = [], []
        for ep in usable:
            y = (ep.obs - obs_mean) / obs_std
            u = (ep.action - act_mean) / act_std
            X.append(_regressors(y, u, p, q))
            Y.append(y[max(p, q):])
        X, Y = np.concatenate(X), np.concatenate(Y)
        rows, d = X.shape
        if ridge > 0:  # [X; sqrt(lambda) I] theta = [Y; 0], the bias column unpenalised
            penalty = np.sqrt(ridge * rows) * np.eye(d)[:-1]
            theta = np.linalg.lstsq(np.concatenate([X, penalty]), np.concatenate([Y, np.zeros((d - 1, Y.shape[1]))]),
                                    rcond=None)[0]
        else:
            theta = np.linalg.lstsq(X, Y, rcond=None)[0]
        resid = Y - X @ theta
        cov = resid.T @ resid / max(1, rows - d)
        return cls(p, q, ridge, theta, obs_mean, obs_std, act_mean, act_std, cov, rows)

    @property
    def obs_size(self) -> int:
        return self.theta.shape[1]

    def lag_matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A (p, O, O), B (q, O, A), c (O,)) with y_t = sum_i A[i-1] @ y_{t-i} + sum_j B[j-1] @ u_{t-j} + c,
        normalised units."""
        O, p, q = self.obs_size, self.p, self.q
        n_act = (self.theta.shape[0] - 1 - p * O) // q if q else 0
        A = np.stack([self.theta[i * O:(i + 1) * O].T for i in range(p)])
        B = np.stack([self.theta[p * O + j * n_act:p * O + (j + 1) * n_act].T for j in range(q)]) if q \
            else np.zeros((0, O, 0))
        return A, B, self.theta[-1]

    def spectral_radius(self) -> float:
        """Largest eigenvalue modulus of the companion matrix of A_1 .. A_p: < 1 means the free (input-free)
        rollout settles, > 1 that it diverges."""
        A, _, _ = self.lag_matrices()
        O, p = self.obs_size, self.p
        companion = np.zeros((p * O, p * O))
        companion[:O] = np.concatenate(list(A), 1)
        companion[O:, :-O] = np.eye((p - 1) * O)
        return float(np.abs(np.linalg.eigvals(companion)).max())

    def predict(self, obs: np.ndarray, action: np.ndarray, context: int, horizon: int, samples: int = 0,
                rng: np.random.Generator | None = None) -> np.ndarray:
        """Open-loop rollout after ``context`` steps: obs (N, >= C, O), action (N, >= C+H-1, A) physical units.

        samples = 0: the noise-free point prediction (N, H, O); samples = K: K noisy rollouts (K, N, H, O), the
        noise drawn from ``rng``. Physical units.
        """
        p, q = self.p, self.q
        if context < max(p, q):
            raise ValueError(f"ARX({p}, {q}) needs a context of at least {max(p, q)} steps, got {context}")
        if samples and rng is None:
            raise ValueError("ARX samples need a random generator")
        K = max(1, samples)
        N, O = obs.shape[0], self.obs_size
        y = np.zeros((K, N, context + horizon, O))
        y[:, :, :context] = (obs[:, :context] - self.obs_mean) / self.obs_std
        u = (action[:, :context + horizon - 1] - self.act_mean) / self.act_std
        with np.errstate(over="ignore", invalid="ignore"):  # an unstable fit diverges; the scores show it
            for t in range(context, context + horizon):
                self._step(y, u, t, K, N)
                if samples:
                    y[:, :, t] += rng.standard_normal((K, N, O)) @ self.noise_factor.T
        out = y[:, :, context:] * self.obs_std + self.obs_mean
        return out if samples else out[0]

    def one_step(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """One-step forecasts with the measured regressors at every step: obs (N, T, O), action (N, T, A) physical
        -> (N, T, O) physical, y_t from y_{t-1} .. y_{t-p} and u_{t-1} .. u_{t-q}; NaN for t < max(p, q)."""
        y = (np.asarray(obs, np.float64) - self.obs_mean) / self.obs_std
        u = (np.asarray(action, np.float64) - self.act_mean) / self.act_std
        out = np.full(y.shape, np.nan)
        m = max(self.p, self.q)
        for i in range(len(y)):
            out[i, m:] = _regressors(y[i], u[i], self.p, self.q) @ self.theta
        return out * self.obs_std + self.obs_mean

    def _step(self, y: np.ndarray, u: np.ndarray, t: int, K: int, N: int) -> None:
        """y[:, :, t] from the p earlier steps of y (K, N, T, O) and the q earlier actions u (N, T, A)."""
        p, q = self.p, self.q
        parts = [y[:, :, t - i] for i in range(1, p + 1)]
        parts += [np.broadcast_to(u[:, t - j], (K,) + u[:, t - j].shape) for j in range(1, q + 1)]
        y[:, :, t] = np.concatenate(parts + [np.ones((K, N, 1))], -1) @ self.theta


def _safe_std(x: np.ndarray) -> np.ndarray:
    s = x.std(0)
    return np.where(s > 1e-12, s, 1.0)


def select_lags(episodes: list[Episode], context: int, horizon: int, candidates=(1, 2, 3, 4), ridge: float = 1e-4,
                per_run: int = 4, obs_mean=None, obs_std=None, act_mean=None, act_std=None) -> tuple[int, dict]:
    """Choose p = q for ARX by open-loop validation inside the training runs.

    Every fourth training run (at least one) is held out; each candidate lag is fitted on the others and scored by
    its normalised MSE, averaged over horizons 1..H, dimensions and ``per_run`` windows per held-out run. The
    smallest lag within 1 % (or 0.001) of the best score wins. Returns (lag, {lag: score}); needs >= 2 training runs.
    """
    candidates = sorted(c for c in candidates if c <= context)
    if len(episodes) < 2 or not candidates:
        raise ValueError("choosing ARX lags needs at least 2 training runs and a lag <= the context")
    held = [i for i in range(len(episodes)) if i % 4 == 3] or [len(episodes) - 1]
    fit_runs = [ep for i, ep in enumerate(episodes) if i not in held]
    score_runs = [episodes[i] for i in held]
    wins = windows(score_runs, context + horizon, per_run)
    if not wins:
        raise ValueError(f"no training run has {context + horizon} steps to choose ARX lags on")
    obs, act = window_arrays(score_runs, wins, context + horizon)
    stats = dict(obs_mean=obs_mean, obs_std=obs_std, act_mean=act_mean, act_std=act_std)
    std = obs_std if obs_std is not None else _safe_std(np.concatenate([ep.obs for ep in episodes]))
    scores = {}
    for lag in candidates:
        model = ARX.fit(fit_runs, lag, lag, ridge, **stats)
        err = ((model.predict(obs, act, context, horizon) - obs[:, context:]) / std) ** 2
        scores[lag] = float(err.mean()) if np.isfinite(err).all() else float("inf")
    best = min(scores.values())
    return next(lag for lag in candidates if scores[lag] <= best + max(0.01 * best, 1e-3)), scores
