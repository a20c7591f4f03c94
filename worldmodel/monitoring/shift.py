"""Mean-shift statistic of the world model's one-step residuals: a multivariate EWMA (Lowry et al. 1992).

A fault that offsets readings by less than the model's per-step error, or bends the plant slowly (a sensor bias
that the temperature controller hides, a drift, fouling), moves the mean of the residuals r_t (observation minus
the prior's predictive mean, normalised units) while each single step stays unremarkable: a per-step likelihood
averages it away, a running mean keeps it.

    x_t = (r_t - mean) B                  features (d,): every field of up to ``WIDE`` columns whole, a wider one
                                          (a spectrum) by the top ``components`` principal directions of what it
                                          reads on normal runs (the model's predictions of it)
    m_t = (1 - lam) m_{t-1} + lam x_t     m = 0 during the warm-up
    g_t = log |(m_t - c) W|^2             c, W: centre and whitening of m itself on normal runs

A spectrum's features are the directions in which the spectrum itself varies, not those in which its residuals
vary most: those are where the model errs most, which the whitening discounts anyway, while a fault that moves the
chemistry shows along the first. On the reactor the first direction is the concentrations (R^2 0.99 on Ca, Cb),
the second mostly the baseline's offset; together 95 % of the spectrum's variance.

W comes from the covariance of m (not from that of x scaled by lam / (2 - lam)), so the residuals' slow errors
(the model's error depends on the operating point) count as normal spread, and directions in which normal
errors are small count the most: a thermocouple that disagrees with the headspace pressure its temperature sets
is such a direction. The covariance is estimated with the top ``TRIM`` of the calibration steps left out, three
times over (rare fast transients of normal runs must not set it), and shrunk towards its diagonal when the
calibration holds few independent states. Shapes: T steps, O columns, d features.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from worldmodel.pca import principal_axes

WIDE = 8
"""Fields with more columns than this enter by their principal directions."""
TRIM = 0.01
"""Share of calibration steps, the most extreme, left out of the covariance of m."""
EIG_FLOOR = 1e-6
"""Directions whose variance is below this share of the largest are dropped from the whitening."""


@dataclass
class ShiftModel:
    """What ``fit`` learns from normal runs; ``to_dict`` / ``from_dict`` store it with the calibration."""

    lam: float
    """EWMA weight of the newest residual."""
    mean: np.ndarray
    """(O,) mean residual on the calibration runs."""
    basis: np.ndarray
    """(O, d) features from centred residuals."""
    center: np.ndarray
    """(d,) mean of m on the calibration runs."""
    whiten: np.ndarray
    """(d, r) whitening of m: (m - center) @ whiten has unit covariance."""
    feature_field: np.ndarray
    """(d,) index of the field each feature comes from."""

    def features(self, resid: np.ndarray) -> np.ndarray:
        """(T, d) from residuals (T, O); a missing (NaN) column counts as no evidence (0)."""
        return np.nan_to_num(np.asarray(resid, np.float64) - self.mean) @ self.basis

    def statistic(self, m: np.ndarray) -> np.ndarray:
        """g (T,) from EWMA states m (T, d)."""
        return np.log(np.sum(((m - self.center) @ self.whiten) ** 2, 1) + 1e-12)

    def field_scores(self, m: np.ndarray, fields: int) -> np.ndarray:
        """(T, F): each field's part of the statistic, sqrt(max(0, p_f)) with p_f = sum over its features j of
        (m - c)_j [W W^T (m - c)]_j, the contribution decomposition of a T^2 (the p_f add up to exp(g)): whose
        running mean moved in a direction that normal runs do not take."""
        dev = m - self.center
        part = dev * ((dev @ self.whiten) @ self.whiten.T)
        out = np.zeros((len(m), fields))
        for f in range(fields):
            cols = self.feature_field == f
            if cols.any():
                out[:, f] = np.sqrt(np.maximum(part[:, cols].sum(1), 0.0))
        return out

    def to_dict(self) -> dict:
        return {"lam": self.lam, "mean": self.mean.tolist(), "basis": self.basis.tolist(),
                "center": self.center.tolist(), "whiten": self.whiten.tolist(),
                "feature_field": self.feature_field.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "ShiftModel":
        basis = np.asarray(d["basis"], np.float64)
        return cls(float(d["lam"]), np.asarray(d["mean"], np.float64), basis.reshape(len(d["mean"]), -1),
                   np.asarray(d["center"], np.float64), np.asarray(d["whiten"], np.float64).reshape(basis.shape[1], -1),
                   np.asarray(d["feature_field"], np.int64))


class ShiftTracker:
    """The EWMA state m of one run, carried across calls: ``update`` in chunks gives the one-pass statistic."""

    def __init__(self, model: ShiftModel, warmup: int):
        self.model, self.warmup = model, warmup
        self.m = np.zeros(model.basis.shape[1])
        self.t = 0

    def states(self, resid: np.ndarray) -> np.ndarray:
        """m (n, d) after each of n more residuals (n, O)."""
        x = self.model.features(resid)
        out = np.empty_like(x)
        lam = self.model.lam
        for i in range(len(x)):
            self.m = np.zeros_like(self.m) if self.t < self.warmup else (1 - lam) * self.m + lam * x[i]
            out[i] = self.m
            self.t += 1
        return out

    def update(self, resid: np.ndarray) -> np.ndarray:
        """g (n,) for n more residuals (n, O)."""
        return self.model.statistic(self.states(resid))


def feature_basis(resid: np.ndarray, signal: np.ndarray | None, fields: list[tuple[str, slice]],
           components: int) -> tuple[np.ndarray, np.ndarray]:
    """(O, d): identity columns for narrow fields; for wide ones, the top principal directions of ``signal`` (N', O)
    there, or of ``resid`` (N, O) where there is no signal or it does not vary in that field; and (d,) their
    fields."""
    O = resid.shape[1]
    cols, owner = [], []
    for f, (_, sl) in enumerate(fields):
        idx = np.arange(O)[sl]
        if len(idx) <= WIDE:
            directions = np.eye(len(idx))
        else:
            part = signal[:, idx] if signal is not None and np.ptp(signal[:, idx], 0).max() > 0 else resid[:, idx]
            directions = principal_axes(part)[2][:, :components].T
        for v in directions:
            e = np.zeros(O)
            e[idx] = v
            cols.append(e)
            owner.append(f)
    return np.stack(cols, 1), np.asarray(owner, np.int64)


def _whitening(m: np.ndarray, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """(center (d,), whiten (d, r)) of states m (N, d), trimmed of its most extreme ``TRIM`` three times over.

    The covariance is shrunk towards its diagonal by d / n (at most 1), n = N lam / (2 - lam) the number of
    independent states that N steps of an EWMA hold: few calibration steps must not make a whitening that finds
    every new run surprising."""
    keep = np.ones(len(m), bool)
    shrink = min(1.0, m.shape[1] / max(len(m) * lam / (2 - lam), 1e-9))
    for _ in range(3):
        center = m[keep].mean(0)
        cov = np.atleast_2d(np.cov(m[keep].T))
        cov = (1 - shrink) * cov + shrink * np.diag(np.diag(cov))
        w, v = np.linalg.eigh(cov)
        ok = w > max(w.max(), 1e-300) * EIG_FLOOR
        whiten = v[:, ok] / np.sqrt(w[ok])
        d2 = np.sum(((m - center) @ whiten) ** 2, 1)
        keep = d2 <= np.quantile(d2, 1 - TRIM)
    return center, whiten


def pooled_signal(signals: list[np.ndarray] | None, warmup: int) -> np.ndarray | None:
    """The complete rows (N', O) of runs' signals [(T_i, O)] after their warm-ups, pooled; None without signals or
    with fewer than 10 such rows (``feature_basis`` then takes a wide field's directions from its residuals)."""
    if signals is None:
        return None
    signal = np.concatenate([np.asarray(x, np.float64)[warmup:] for x in signals])
    signal = signal[np.isfinite(signal).all(1)]
    return signal if len(signal) >= 10 else None


def fit(resids: list[np.ndarray], fields: list[tuple[str, slice]], lam: float, components: int,
        warmup: int, signals: list[np.ndarray] | None = None) -> ShiftModel:
    """The shift model of normal runs' residuals [(T_i, O)] (their steps after the warm-up); a wide field's
    directions come from ``signals`` [(T_i, O)] (the readings, or the model's predictions of them: the columns of a
    wide field share one unit), or from the residuals themselves where None or where the signal does not vary."""
    body = np.concatenate([np.asarray(r, np.float64)[warmup:] for r in resids])
    ok = np.isfinite(body).all(1)
    if ok.sum() < 10:
        raise ValueError("the shift statistic needs at least 10 complete calibration steps")
    mean = body[ok].mean(0)
    basis, owner = feature_basis(body[ok] - mean, pooled_signal(signals, warmup), fields, components)
    d = basis.shape[1]
    model = ShiftModel(lam, mean, basis, np.zeros(d), np.eye(d), owner)
    states = np.concatenate([ShiftTracker(model, warmup).states(r)[warmup:] for r in resids])
    model.center, model.whiten = _whitening(states, lam)
    return model


def statistic(model: ShiftModel, resid: np.ndarray, warmup: int) -> np.ndarray:
    """g (T,) of one whole run's residuals (T, O): what ``ShiftTracker`` gives step by step."""
    return ShiftTracker(model, warmup).update(resid)
