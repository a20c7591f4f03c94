"""Analytical redundancy: readings that other readings fix at every instant, checked against them step by step.

Some readings are tied to others by physics at each moment, not through the dynamics: on the reactor, the headspace
pressure is a function of the reactor temperature (inert gas plus the solvent's vapour pressure). Such a relation
survives every transient of normal operation, so what it leaves is the sensors' own noise; a sensor fault breaks it
for as long as it lasts. The one-step forecast cannot see that: it starts from the last readings, so after one
step it has adopted a biased reading and its innovation is a single spike. This is the parity check of
fault-detection practice (Chow and Willsky 1984), learned from normal runs instead of written down:

    u      = (o_s - center) / scale                     the scalar readings, robustly standardised (S,)
    o^_i   = beta_i . phi(u_{J_i})                      reading i from a few others J_i: every monomial of them up
                                                         to ``DEGREE``, least squares on normal runs
    r_i    = (u_i - o^_i - c_i) / s_i                    the parity residual, over its robust scale on those runs

J_i is chosen greedily: the one other reading that predicts u_i best, then another only where it shrinks the
residual's scale by ``MIN_GAIN`` (a reading that helps only through the dynamics adds its transients to the
residual; on the reactor the temperature is predicted from the pressure alone).

A relation is kept where it is one: its residual's robust scale is at most ``MAX_RATIO`` of the reading's (it
explains at least 99 % of it), and the residual is white (lag-1 autocorrelation at most ``MAX_LAG1``: a relation
that holds only through the dynamics, a jacket temperature from the coolant's, leaves slow, heavy-tailed errors).
Two kept residuals correlated beyond ``MAX_CORR`` are one relation seen from both ends (T from P and P from T);
the one with the smaller ratio stays. The monitor tests the kept residuals with the innovation term's CUSUM
(``innovation``), each under its own threshold; an alarm names the relation's reading and the readings it is
computed from (a parity check says that some reading of the relation is off, not which).

Wide fields (a spectrum) take no part: neither predicted nor predicting. A missing reading gives NaN residuals
for every relation that reads it (no evidence). Shapes: T steps, O columns, S scalar columns, m relations.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .robust import robust_center_scale

DEGREE = 3
"""Highest degree of the monomials a reading is predicted from."""
MAX_RATIO = 0.1
"""A relation's residual scale over its reading's, at most."""
MAX_LAG1 = 0.2
"""The residual's lag-1 autocorrelation (median over the runs), at most: a static relation leaves white noise."""
MAX_CORR = 0.9
"""Two residuals correlated beyond this (in absolute value) are one relation."""
MIN_GAIN = 0.1
"""Another reading joins a relation only where it shrinks the residual's robust scale by this share."""
MAX_ROWS = 50_000
"""Normal steps the regressions are fitted on, at most (evenly spaced over all of them)."""


def monomials(n: int, degree: int = DEGREE) -> np.ndarray:
    """(F, n) exponents of every monomial of n variables up to ``degree``, the constant first."""
    rows = [np.zeros(n, np.int64)]
    for d in range(1, degree + 1):
        for comb in itertools.combinations_with_replacement(range(n), d):
            e = np.zeros(n, np.int64)
            for j in comb:
                e[j] += 1
            rows.append(e)
    return np.stack(rows)


def _design(u: np.ndarray, powers: np.ndarray) -> np.ndarray:
    """(N, F) the monomials ``powers`` (F, n) of u (N, n)."""
    return np.prod(u[:, None, :] ** powers[None], axis=2)


@dataclass
class ParityModel:
    """What ``fit`` learns; ``to_dict`` / ``from_dict`` store it with the calibration."""

    columns: np.ndarray
    """(S,) the scalar columns, in observation order."""
    column_field: np.ndarray
    """(S,) the field of each."""
    in_center: np.ndarray
    """(S,) their median on normal runs."""
    in_scale: np.ndarray
    """(S,) their robust scale."""
    target: np.ndarray
    """(m,) each relation's reading, an index into ``columns``."""
    inputs: list[np.ndarray]
    """Per relation, the readings J_i it is predicted from (indices into ``columns``)."""
    coef: list[np.ndarray]
    """Per relation, its least-squares weights on the monomials of those readings (``monomials(len(J_i))``)."""
    center: np.ndarray
    """(m,) the residuals' median on normal runs."""
    scale: np.ndarray
    """(m,) their robust scale."""
    ratio: np.ndarray
    """(m,) residual scale over the reading's (what kept the relation)."""
    field: np.ndarray
    """(m,) the field of each relation's reading."""
    degree: int = DEGREE

    def __len__(self) -> int:
        return len(self.target)

    def residuals(self, obs: np.ndarray) -> np.ndarray:
        """(T, m) standardised parity residuals of readings obs (T, O), physical units; NaN where a reading the
        relation needs is missing."""
        u = (np.asarray(obs, np.float64)[:, self.columns] - self.in_center) / self.in_scale
        out = np.empty((len(u), len(self.target)))
        for j, (i, inputs, coef) in enumerate(zip(self.target, self.inputs, self.coef)):
            pred = _design(u[:, inputs], monomials(len(inputs), self.degree)) @ coef
            out[:, j] = (u[:, i] - pred - self.center[j]) / self.scale[j]
        return out

    def input_fields(self) -> list[list[int]]:
        """Per relation, the fields of the readings it is computed from."""
        return [[int(self.column_field[j]) for j in inputs] for inputs in self.inputs]

    def to_dict(self) -> dict:
        return {"columns": self.columns.tolist(), "column_field": self.column_field.tolist(),
                "in_center": self.in_center.tolist(),
                "in_scale": self.in_scale.tolist(), "target": self.target.tolist(),
                "inputs": [j.tolist() for j in self.inputs], "coef": [c.tolist() for c in self.coef],
                "center": self.center.tolist(), "scale": self.scale.tolist(), "ratio": self.ratio.tolist(),
                "field": self.field.tolist(), "degree": self.degree}

    @classmethod
    def from_dict(cls, d: dict) -> "ParityModel":
        return cls(np.asarray(d["columns"], np.int64), np.asarray(d["column_field"], np.int64),
                   np.asarray(d["in_center"], np.float64),
                   np.asarray(d["in_scale"], np.float64), np.asarray(d["target"], np.int64),
                   [np.asarray(j, np.int64) for j in d["inputs"]], [np.asarray(c, np.float64) for c in d["coef"]],
                   np.asarray(d["center"], np.float64), np.asarray(d["scale"], np.float64),
                   np.asarray(d["ratio"], np.float64), np.asarray(d["field"], np.int64), int(d.get("degree", DEGREE)))


def _lag1(r: np.ndarray, lengths: list[int]) -> float:
    """Median over the runs (their lengths) of the lag-1 autocorrelation of residuals r (sum(lengths),)."""
    out, k = [], 0
    for n in lengths:
        x = r[k:k + n]
        k += n
        x = x[np.isfinite(x)] - np.nanmean(x) if np.isfinite(x).sum() > 2 else None
        if x is not None and np.sum(x * x) > 0:
            out.append(float(np.sum(x[1:] * x[:-1]) / np.sum(x * x)))
    return float(np.median(out)) if out else 1.0


def _regress(u: np.ndarray, rows: np.ndarray, i: int, inputs: list[int]) -> tuple[np.ndarray, np.ndarray, float]:
    """(coef, residual over every step, its robust scale) of reading i from the monomials of ``inputs``, fitted on
    ``rows``."""
    powers = monomials(len(inputs))
    design = _design(u[rows][:, inputs], powers)
    gram = design.T @ design
    coef = np.linalg.solve(gram + 1e-8 * np.trace(gram) * np.eye(len(gram)), design.T @ u[rows, i])
    r = u[:, i] - _design(u[:, inputs], powers) @ coef
    return coef, r, float(robust_center_scale(r[np.isfinite(r)])[1])


def fit(obs_runs: list[np.ndarray], fields: list[tuple[str, slice]], warmup: int = 0) -> ParityModel:
    """The relations among the scalar readings of normal runs [(T_i, O)] (their steps after the warm-up); none
    (a model of length 0) where fewer than two scalar readings vary or none is fixed by the others."""
    scalar = [(f, sl.start) for f, (_, sl) in enumerate(fields) if sl.stop - sl.start == 1]
    body = [np.asarray(o, np.float64)[warmup:] for o in obs_runs]
    cols = np.asarray([c for _, c in scalar], np.int64)
    owners = np.asarray([f for f, _ in scalar], np.int64)
    empty = ParityModel(cols, owners, np.zeros(len(cols)), np.ones(len(cols)), np.zeros(0, np.int64), [], [],
                        np.zeros(0), np.ones(0), np.zeros(0), np.zeros(0, np.int64))
    if len(cols) < 2 or not body:
        return empty
    x = np.concatenate([b[:, cols] for b in body])
    ok = np.isfinite(x).all(1)
    if ok.sum() < 10 * len(monomials(len(cols) - 1)):
        return empty
    in_center, in_scale = robust_center_scale(x[ok])
    u = (x - in_center) / in_scale
    rows = np.flatnonzero(ok)
    rows = rows[np.linspace(0, len(rows) - 1, min(len(rows), MAX_ROWS)).astype(np.int64)]
    varying = [i for i in range(len(cols)) if np.ptp(u[ok, i]) > 0]
    cands = []  # (ratio, i, inputs, coef, residual over all steps)
    for i in varying:
        inputs: list[int] = []
        coef, r, ratio = np.zeros(1), u[:, i], 1.0  # the reading's own robust scale is 1
        while len(inputs) < len(varying) - 1:  # the reading that shrinks the residual most, while it does
            trials = [(j, *_regress(u, rows, i, inputs + [j])) for j in varying if j != i and j not in inputs]
            j, c, rr, sc = min(trials, key=lambda t: t[3])
            if sc > (1.0 - MIN_GAIN) * ratio:
                break
            inputs, coef, r, ratio = inputs + [j], c, rr, sc
        if inputs and ratio <= MAX_RATIO and _lag1(r, [len(b) for b in body]) <= MAX_LAG1:
            cands.append((ratio, i, inputs, coef, r))
    kept: list[tuple] = []
    for c in sorted(cands, key=lambda c: c[0]):
        if all(abs(np.corrcoef(c[4][ok], k[4][ok])[0, 1]) <= MAX_CORR for k in kept):
            kept.append(c)
    if not kept:
        return empty
    center, scale = robust_center_scale(np.stack([k[4][ok] for k in kept], 1))
    return ParityModel(cols, owners, in_center, in_scale, np.asarray([k[1] for k in kept], np.int64),
                       [np.asarray(k[2], np.int64) for k in kept], [k[3] for k in kept], center, scale,
                       np.asarray([k[0] for k in kept]), owners[[k[1] for k in kept]])
