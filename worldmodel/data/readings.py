"""Readings: what a user watches, one per observation field, each scored on its own.

A reading is one field of one observation channel (a :class:`plants.recording.Column`): a temperature, a pressure,
one spectrum. A scalar field's score is the normalised MSE of its column. A vector field (a 128-wavelength
spectrum, a joint-position vector) is one reading too, scored in the space of its leading principal components:

    x~ = (x - mean) / std                     per column, the training split's statistics
    c  = x~ @ V_k                             V_k (n, k): the leading eigenvectors of cov(x~) on the training split
    nmse = sum_j (c_pred,j - c_true,j)^2 / sum_j lambda_j      lambda_j: their eigenvalues

k is the fewest components that explain ``EXPLAINED`` of the field's normalised variance (at most
``MAX_COMPONENTS``). The score is the share of the field's signal (the variance the leading components carry) that
the prediction misses, 1.0 being "no better than the training mean", like a scalar's. Components beyond k are mostly
the instrument's white noise, which no predictor can forecast and which would otherwise swamp the score (a
spectrum's per-wavelength noise is a few per cent of its variance, but spread evenly over all wavelengths it
dominates the mean over them); the per-column mean over the field, the old channel figure, is reported beside it.

Shapes: N windows, H horizon steps, O observation columns, R readings, K samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plants.recording import Columns
from worldmodel.pca import principal_axes

EXPLAINED = 0.99
"""Share of a vector field's normalised variance its leading components must explain."""
MAX_COMPONENTS = 16


@dataclass(frozen=True)
class Reading:
    """One field: its label ``"topic.field"``, its columns, and for a vector field its principal basis."""

    name: str
    columns: slice
    basis: np.ndarray | None = None
    """(n, k) leading eigenvectors of the field's normalised covariance; None for a scalar."""
    variance: np.ndarray | None = None
    """(k,) their eigenvalues: the variance of each component on the training split."""
    explained: float = 1.0
    """Share of the field's normalised variance the k components carry (1.0 for a scalar)."""

    @property
    def components(self) -> int:
        return 1 if self.basis is None else self.basis.shape[1]

    def describe(self) -> dict:
        """The JSON form (metrics.json's data.readings entries); :func:`from_described` reads it back."""
        out = {"columns": [self.columns.start, self.columns.stop], "components": self.components,
               "explained": float(self.explained)}
        if self.basis is not None:
            out.update(basis=self.basis.tolist(), variance=self.variance.tolist())
        return out


def from_described(described: dict[str, dict]) -> list[Reading]:
    """The readings of a report's ``data.readings`` ({name: ``Reading.describe()``}), in order."""
    out = []
    for name, d in described.items():
        s = slice(*d["columns"])
        if "basis" not in d:
            out.append(Reading(name, s))
        else:
            out.append(Reading(name, s, np.asarray(d["basis"], np.float64), np.asarray(d["variance"], np.float64),
                               float(d["explained"])))
    return out


def fit(columns: Columns, train_obs: list[np.ndarray], obs_mean: np.ndarray, obs_std: np.ndarray,
        explained: float = EXPLAINED, max_components: int = MAX_COMPONENTS) -> list[Reading]:
    """The readings of ``columns``, vector fields' bases fitted on ``train_obs`` (a list of (T, O) training runs)
    normalised with (obs_mean, obs_std) (O,)."""
    out = []
    for col, s in columns.spans():
        name = f"{col.topic}.{col.field}"
        if col.size == 1:
            out.append(Reading(name, s))
            continue
        x = np.concatenate([np.asarray(o[:, s], np.float64) for o in train_obs])
        _, w, v = principal_axes((x - obs_mean[s]) / obs_std[s])
        total = w.sum()
        share = np.cumsum(w) / total if total > 0 else np.ones_like(w)
        k = int(min(max_components, col.size, np.searchsorted(share, explained - 1e-12) + 1))
        out.append(Reading(name, s, v[:, :k].copy(), np.maximum(w[:k], 1e-12), float(share[k - 1])))
    return out


def coords(x: np.ndarray, reading: Reading, obs_std: np.ndarray) -> np.ndarray:
    """A reading's coordinates up to a constant offset (which differences, intervals and step changes do not
    see): x (..., O) physical -> (..., k), the normalised column of a scalar, a vector field's principal component
    scores, each divided by its training standard deviation."""
    s = reading.columns
    xn = np.asarray(x, np.float64)[..., s] / obs_std[s]
    return xn if reading.basis is None else (xn @ reading.basis) / np.sqrt(reading.variance)


def squared_error(pred: np.ndarray, truth: np.ndarray, readings: list[Reading], obs_std: np.ndarray) -> np.ndarray:
    """Each reading's normalised squared error: pred and truth (..., O) physical -> (..., R).

    A vector field's is the variance-weighted mean over its components (see the module docstring)."""
    out = []
    for r in readings:
        d2 = (coords(pred, r, obs_std) - coords(truth, r, obs_std)) ** 2
        if r.basis is None:
            out.append(d2[..., 0])
        else:
            out.append((d2 * r.variance).sum(-1) / r.variance.sum())
    return np.stack(out, -1)


def step_change(x: np.ndarray, readings: list[Reading], obs_std: np.ndarray) -> np.ndarray:
    """Mean absolute step-to-step change of each reading over a trajectory: x (..., T, O) physical -> (..., R), in
    normalised units (a vector field's: the root of its variance-weighted squared change, the same units)."""
    out = []
    for r in readings:
        d = np.diff(coords(x, r, obs_std), axis=-2)
        if r.basis is None:
            out.append(np.abs(d[..., 0]).mean(-1))
        else:
            out.append(np.sqrt((d ** 2 * r.variance).sum(-1) / r.variance.sum()).mean(-1))
    return np.stack(out, -1)


def short_name(name: str, names: list[str]) -> str:
    """A reading's field name where that is unique among ``names`` ('/cstr/sensors.T_K' -> 'T_K'), else the whole
    label."""
    field = name.rsplit(".", 1)[-1]
    return field if sum(n.rsplit(".", 1)[-1] == field for n in names) == 1 else name
