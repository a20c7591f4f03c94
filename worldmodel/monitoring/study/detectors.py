"""Classical fault detectors to compare the world model's monitor with, fitted on normal runs (numpy only).

    PCA        x standardised with the training mean and std; loadings P (V, k) of the k leading principal
               components (the fewest that explain ``variance`` of the training variance), eigenvalues lambda
               T^2 = sum_i t_i^2 / lambda_i with t = P^T x       variation inside the model's subspace
               SPE = ||x - P P^T x||^2  (the Q statistic)        variation the subspace does not explain
    DPCA       the same on lagged, stacked variables [x_t, x_{t-1}, ..., x_{t-l}] (Ku, Storer, Georgakis 1995)
    residuals  one-step prediction residuals e_t = x_t - x_hat_t, scored as sum_c e_c^2 / sigma_c^2 with sigma_c^2
               the mean squared residual on normal runs: from an ARX model o_t = A o_{t-1} + B u_{t-1} + C u_t + c
               fitted by ridge least squares (u_t: the action decided at t, which readings of the applied input at t
               already show), or from the world model's prior predictive mean (``score.corrected``); or, over
               their scale, as innovations tested sequentially (``ARXDetector.innovations``, the CUSUM of
               ``worldmodel.monitoring.innovation``)

Variables x are the observation columns and the actions (the process variables a plant historian holds).
Every statistic is (T,) per run, NaN where it is undefined (the first l steps of DPCA); thresholds are set by
``worldmodel.monitoring.study.detection`` on normal runs, the same way for every detector. Shapes: T steps, V variables.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def variables(obs: np.ndarray, action: np.ndarray) -> np.ndarray:
    """(T, V) process variables of a run: observations (T, O) beside actions (T, A), float64."""
    return np.concatenate([np.asarray(obs, np.float64), np.asarray(action, np.float64)], 1)


def lagged(x: np.ndarray, lags: int) -> np.ndarray:
    """(T, V (lags + 1)) rows [x_t, x_{t-1}, ..., x_{t-lags}]; the first ``lags`` rows are NaN."""
    T, V = x.shape
    out = np.full((T, V * (lags + 1)), np.nan)
    for j in range(lags + 1):
        out[j:, j * V:(j + 1) * V] = x[:T - j]
    out[:lags] = np.nan  # incomplete rows: no statistic there
    return out


@dataclass
class PCA:
    """A PCA model of normal data: standardisation, loadings (V, k), eigenvalues (k,)."""

    mean: np.ndarray
    std: np.ndarray
    loadings: np.ndarray
    eigenvalues: np.ndarray
    explained: float
    """Share of the standardised training variance the k components explain."""

    @classmethod
    def fit(cls, runs: list[np.ndarray], variance: float = 0.95, max_components: int | None = None) -> "PCA":
        """Fit on runs [(T_i, V)] (rows with NaN left out), keeping the fewest components that explain
        ``variance`` of the total (at most ``max_components``)."""
        x = np.concatenate(runs)
        x = x[np.isfinite(x).all(1)]
        if len(x) < 2:
            raise ValueError("PCA needs at least two complete rows of normal data")
        mean, std = x.mean(0), x.std(0)
        std = np.where(std > 1e-9 * (np.abs(mean) + 1e-12), std, 1.0)
        xs = (x - mean) / std
        _, s, vt = np.linalg.svd(xs, full_matrices=False)
        lam = s ** 2 / (len(xs) - 1)
        share = np.cumsum(lam) / lam.sum()
        k = int(np.searchsorted(share, variance) + 1)
        k = min(k, max_components or k, len(lam))
        return cls(mean, std, vt[:k].T, lam[:k], float(share[k - 1]))

    @property
    def components(self) -> int:
        return self.loadings.shape[1]

    def statistics(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T^2 (T,), SPE (T,)) of rows x (T, V); NaN rows give NaN."""
        xs = (x - self.mean) / self.std
        t = xs @ self.loadings
        t2 = (t ** 2 / self.eigenvalues).sum(1)
        spe = ((xs - t @ self.loadings.T) ** 2).sum(1)
        return t2, spe


class PCADetector:
    """T^2 and SPE of static PCA (lags = 0) or dynamic PCA (lags >= 1) on the process variables."""

    def __init__(self, lags: int = 0, variance: float = 0.95, max_components: int | None = None):
        self.lags, self.variance, self.max_components = lags, variance, max_components
        self.pca: PCA | None = None

    def _rows(self, obs, action) -> np.ndarray:
        x = variables(obs, action)
        return lagged(x, self.lags) if self.lags else x

    def fit(self, runs: list[tuple[np.ndarray, np.ndarray]]) -> "PCADetector":
        """Fit on normal runs [(obs (T, O), action (T, A))]."""
        self.pca = PCA.fit([self._rows(o, a) for o, a in runs], self.variance, self.max_components)
        return self

    def statistics(self, obs, action) -> dict[str, np.ndarray]:
        """{"t2": (T,), "spe": (T,)} of one run."""
        t2, spe = self.pca.statistics(self._rows(obs, action))
        return {"t2": t2, "spe": spe}


def residual_scale(residuals: list[np.ndarray]) -> np.ndarray:
    """(V,) sigma_c^2: mean squared residual per column over normal runs [(T_i, V)] (NaN entries left out)."""
    r = np.concatenate(residuals)
    s2 = np.nanmean(r ** 2, 0)
    return np.where(np.isfinite(s2) & (s2 > 1e-12), s2, 1.0)


def residual_statistic(resid: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(T,) mean over columns of e_c^2 / sigma_c^2 for residuals (T, V); NaN entries (missing) left out, NaN
    where a step has none (an ARX's first steps)."""
    x = resid ** 2 / scale
    have = np.isfinite(x).sum(1)
    return np.where(have > 0, np.nansum(x, 1) / np.maximum(have, 1), np.nan)


class ARXDetector:
    """One-step residuals of a linear model of the observations: o_t = A o_{t-1} + B u_{t-1} + C u_t + c
    (standardised units, ridge ``ridge``); the statistic is ``residual_statistic`` with the training runs' residual
    scale."""

    def __init__(self, ridge: float = 1e-3):
        self.ridge = ridge
        self.scale: np.ndarray | None = None

    def _design(self, obs, action) -> tuple[np.ndarray, np.ndarray]:
        o = (np.asarray(obs, np.float64) - self.o_mean) / self.o_std
        u = (np.asarray(action, np.float64) - self.u_mean) / self.u_std
        reg = np.concatenate([o[:-1], u[:-1], u[1:], np.ones((len(o) - 1, 1))], 1)
        return reg, o[1:]

    def fit(self, runs: list[tuple[np.ndarray, np.ndarray]]) -> "ARXDetector":
        """Least squares on normal runs [(obs (T, O), action (T, A))]."""
        o_all = np.concatenate([o for o, _ in runs]).astype(np.float64)
        u_all = np.concatenate([a for _, a in runs]).astype(np.float64)
        self.o_mean, self.u_mean = o_all.mean(0), u_all.mean(0)
        self.o_std = np.where(o_all.std(0) > 1e-9, o_all.std(0), 1.0)
        self.u_std = np.where(u_all.std(0) > 1e-9, u_all.std(0), 1.0)
        X, Y = zip(*(self._design(o, a) for o, a in runs))
        X, Y = np.concatenate(X), np.concatenate(Y)
        gram = X.T @ X + self.ridge * len(X) * np.eye(X.shape[1])
        self.coef = np.linalg.solve(gram, X.T @ Y)
        self.scale = residual_scale([self.residuals(o, a) for o, a in runs])
        return self

    def residuals(self, obs, action) -> np.ndarray:
        """(T, O) one-step residuals in standardised units; the first row is NaN (nothing to predict from)."""
        X, Y = self._design(obs, action)
        return np.concatenate([np.full((1, Y.shape[1]), np.nan), Y - X @ self.coef])

    def innovations(self, obs, action) -> np.ndarray:
        """(T, O) one-step residuals over their root mean square on the training runs: unit innovations in normal
        operation (``worldmodel.monitoring.innovation``'s input); the first row is NaN."""
        return self.residuals(obs, action) / np.sqrt(self.scale)

    def statistics(self, obs, action) -> dict[str, np.ndarray]:
        return {"residual": residual_statistic(self.residuals(obs, action), self.scale)}
