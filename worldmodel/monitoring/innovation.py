"""Sequential test of one-step innovations: each reading's normalised innovation, a two-sided CUSUM per feature.

A fault shows first in what the forecast could not foresee: the innovation, the measured reading minus its one-step
forecast. Over the forecast's own spread it is unit noise in normal operation; a fault moves its mean. Page's CUSUM
is the sequential test for such a shift (the quickest detection of a mean change of 2k standard deviations at a
given in-control run length, Lorden 1971), run on each feature in both directions:

    nu_t = (o_t - o^_t) / sqrt(spread_t + floor^2)      per column (``normalised``; a model without a spread of its
                                                         own, an ARX, gives its residual over its normal scale)
    x_t  = ((nu_t B) - center) / scale                  features (d,): a narrow field's columns whole, a wide one
                                                         (a spectrum) by its top principal directions
                                                         (``shift.feature_basis``); center, scale: their median and
                                                         robust scale on normal runs
    S+_t = max(0, S+_{t-1} + x_t - k)                   the upward CUSUM, 0 during the warm-up
    S-_t = max(0, S-_{t-1} - x_t - k)                   the downward one
    c_t  = max_j max(S+_j,t, S-_j,t) / h_j              the statistic; its field: the one whose feature holds it

Every feature has its own threshold h_j, set with the monitor's other statistics (``tail.calibrate_tail``: from
the tail of its hourly maxima on normal runs, or at one quantile level with them): so c_t > 1 exactly where some
feature's CUSUM passes
its own. One threshold over all readings would be set by the reading whose normal excursions are largest (on the
reactor, the pressure in a runaway, hundreds of its standard deviations) and bury a coolant reading's fault.
Before calibration h_j = 1. A missing reading (NaN) counts as no evidence (x = 0). Shapes: T steps, O columns, d
features, F fields.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import shift as S
from .robust import robust_center_scale

ALLOWANCE = 0.5
"""k, in standard deviations of the feature: the CUSUM is quickest for shifts near 2k = 1 standard deviation."""


def normalised(resid: np.ndarray, spread: np.ndarray | None, floor: np.ndarray | float) -> np.ndarray:
    """(T, O) innovations resid (T, O) over sqrt(spread + floor^2) (spread None: over the floor alone)."""
    var = np.asarray(floor, np.float64) ** 2 + (0.0 if spread is None else np.asarray(spread, np.float64))
    return np.asarray(resid, np.float64) / np.sqrt(var)


@dataclass
class CusumModel:
    """What ``fit`` learns from normal runs; ``to_dict`` / ``from_dict`` store it with the calibration."""

    k: float
    """Allowance, standard deviations of the standardised feature."""
    basis: np.ndarray
    """(O, d) features from normalised innovations."""
    center: np.ndarray
    """(d,) median of each feature on normal runs."""
    scale: np.ndarray
    """(d,) its robust scale (1.4826 x median absolute deviation)."""
    feature_field: np.ndarray
    """(d,) index of the field each feature comes from."""
    clip: float = math.inf
    """x_t is winsorised to [-clip, clip] before it enters the CUSUM (Lucas and Crosier's robust CUSUM): one huge
    transient of normal operation adds at most clip - k."""
    threshold: np.ndarray | None = None
    """(d,) h_j, each feature's threshold (None: 1, before calibration)."""
    shared: dict[int, list[int]] | None = None
    """Features that implicate more fields than their own: feature -> those fields (a parity relation: the readings
    it is computed from, as suspect as its own)."""

    @property
    def h(self) -> np.ndarray:
        return np.ones(len(self.center)) if self.threshold is None else self.threshold

    def features(self, nu: np.ndarray) -> np.ndarray:
        """(T, d) standardised features of innovations nu (T, O); a missing (NaN) column counts as 0."""
        x = (np.nan_to_num(np.asarray(nu, np.float64)) @ self.basis - self.center) / self.scale
        return np.clip(x, -self.clip, self.clip) if math.isfinite(self.clip) else x

    def field_scores(self, states: np.ndarray, fields: int) -> np.ndarray:
        """(T, F): each field's largest CUSUM over its threshold, from states (T, d) (0 for a field without
        features): over 1 where that field's CUSUM passed its own threshold."""
        ratio = states / self.h
        out = np.zeros((len(states), fields))
        for f in range(fields):
            cols = self.feature_field == f
            for j, more in (self.shared or {}).items():
                cols[j] |= f in more
            if cols.any():
                out[:, f] = ratio[:, cols].max(1)
        return out

    def to_dict(self) -> dict:
        return {"k": self.k, "basis": self.basis.tolist(), "center": self.center.tolist(),
                "scale": self.scale.tolist(), "feature_field": self.feature_field.tolist(),
                "clip": None if not math.isfinite(self.clip) else self.clip,
                "threshold": None if self.threshold is None else self.threshold.tolist(),
                "shared": None if not self.shared else {str(j): list(v) for j, v in self.shared.items()}}

    @classmethod
    def from_dict(cls, d: dict) -> "CusumModel":
        center = np.asarray(d["center"], np.float64)
        return cls(float(d["k"]), np.asarray(d["basis"], np.float64).reshape(-1, len(center)), center,
                   np.asarray(d["scale"], np.float64), np.asarray(d["feature_field"], np.int64),
                   math.inf if d.get("clip") is None else float(d["clip"]),
                   None if d.get("threshold") is None else np.asarray(d["threshold"], np.float64),
                   {int(j): [int(f) for f in v] for j, v in d["shared"].items()} if d.get("shared") else None)


class CusumTracker:
    """The CUSUMs S+, S- of one run, carried across calls: ``states`` in chunks gives the one-pass result."""

    def __init__(self, model: CusumModel, warmup: int):
        self.model, self.warmup = model, warmup
        d = len(model.center)
        self.up, self.down = np.zeros(d), np.zeros(d)
        self.t = 0

    def states(self, nu: np.ndarray) -> np.ndarray:
        """(n, d) max(S+, S-) of every feature after each of n more innovations (n, O) (not over h_j)."""
        x = self.model.features(nu)
        out = np.empty_like(x)
        k = self.model.k
        for i in range(len(x)):
            if self.t < self.warmup:
                self.up[:] = 0.0
                self.down[:] = 0.0
            else:
                self.up = np.maximum(0.0, self.up + x[i] - k)
                self.down = np.maximum(0.0, self.down - x[i] - k)
            out[i] = np.maximum(self.up, self.down)
            self.t += 1
        return out

    def update(self, nu: np.ndarray) -> np.ndarray:
        """c (n,) for n more innovations (n, O)."""
        return (self.states(nu) / self.model.h).max(1)


def fit(nus: list[np.ndarray], fields: list[tuple[str, slice]], k: float = ALLOWANCE, components: int = 2,
        warmup: int = 0, signals: list[np.ndarray] | None = None, clip: float = math.inf) -> CusumModel:
    """The CUSUM model of normal runs' innovations [(T_i, O)] (their steps after the warm-up); a wide field's
    directions from ``signals`` [(T_i, O)] (the readings or their forecasts), else from the innovations."""
    body = np.concatenate([np.asarray(r, np.float64)[warmup:] for r in nus])
    ok = np.isfinite(body).all(1)
    if ok.sum() < 10:
        raise ValueError("the innovation CUSUM needs at least 10 complete calibration steps")
    basis, owner = S.feature_basis(body[ok] - body[ok].mean(0), S.pooled_signal(signals, warmup), fields,
                                   components)
    center, scale = robust_center_scale(body[ok] @ basis)
    return CusumModel(float(k), basis, center, scale, owner, float(clip))


def with_features(model: CusumModel | None, extra: list[np.ndarray], owner: np.ndarray, columns: int,
                  k: float = ALLOWANCE, warmup: int = 0, shared: list[list[int]] | None = None) -> CusumModel:
    """The CUSUM model over ``columns`` innovation columns and m more, already standardised residuals behind them
    (the parity residuals: ``parity``), each a feature of its own owned by ``owner`` (m,) and implicating the fields
    ``shared`` [m lists] too, centred and scaled again on the normal runs ``extra`` [(T_i, m)]; model None: those
    m features alone (the innovations' columns are read but weigh nothing)."""
    m = len(owner)
    base = model or CusumModel(float(k), np.zeros((columns, 0)), np.zeros(0), np.ones(0), np.zeros(0, np.int64))
    body = np.concatenate([np.asarray(r, np.float64)[warmup:] for r in extra])
    center, scale = robust_center_scale(np.nan_to_num(body))
    d0 = base.basis.shape[1]
    basis = np.zeros((columns + m, d0 + m))
    basis[:columns, :d0] = base.basis
    basis[columns:, d0:] = np.eye(m)
    more = {**(base.shared or {}), **{d0 + j: list(v) for j, v in enumerate(shared or []) if v}}
    return CusumModel(base.k, basis, np.concatenate([base.center, center]), np.concatenate([base.scale, scale]),
                      np.concatenate([base.feature_field, np.asarray(owner, np.int64)]), base.clip,
                      shared=more or None)


def statistic(model: CusumModel, nu: np.ndarray, warmup: int) -> np.ndarray:
    """c (T,) of one whole run's innovations (T, O): what ``CusumTracker`` gives step by step."""
    return CusumTracker(model, warmup).update(nu)


def feature_statistics(model: CusumModel, nu: np.ndarray, warmup: int) -> list[np.ndarray]:
    """Each feature's CUSUM max(S+, S-) (T,) of one whole run's innovations (T, O): the d statistics whose
    thresholds calibration sets at one quantile level."""
    return list(CusumTracker(model, warmup).states(nu).T)
