"""Faults of the reactor, with onset time and magnitude, recorded as ground truth for monitoring.

================  ======================================================  ================
kind              effect from the onset t0 on                             magnitude unit
================  ======================================================  ================
catalyst_decay    k0 -> k0 exp(-m (t - t0))                               1/min
fouling           UA -> UA exp(-m (t - t0))                               1/min
cooling_failure   coolant inlet temperature steps up by m                  K
sensor_bias       the reading of ``sensor`` steps by m                     sensor unit
sensor_drift      the reading of ``sensor`` ramps by m (t - t0)            sensor unit/min
stuck_valve       the coolant input freezes at its value at t0             (none)
================  ======================================================  ================

A fault schedule is a tuple of :class:`Fault`; a run holds at most one fault of each kind.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

KINDS: dict[str, tuple[str, tuple[float, float]]] = {
    "catalyst_decay": ("1/min", (0.01, 0.05)),
    "fouling": ("1/min", (0.01, 0.05)),
    "cooling_failure": ("K", (5.0, 20.0)),
    "sensor_bias": ("K", (1.0, 5.0)),
    "sensor_drift": ("K/min", (0.05, 0.5)),
    "stuck_valve": ("", (0.0, 0.0)),
}
"""Fault kind -> (magnitude unit, default range of random magnitudes)."""

SENSOR_FAULTS = ("sensor_bias", "sensor_drift")


@dataclass(frozen=True)
class Fault:
    """One fault: what, when (minutes after the start of the run), how strong, and for sensor faults, where."""

    kind: str
    onset_min: float
    magnitude: float
    sensor: str = "T_K"
    """Field of the sensor channel that a sensor fault corrupts."""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown fault {self.kind!r}; choose from {', '.join(KINDS)}")
        if not (math.isfinite(self.onset_min) and self.onset_min >= 0):
            raise ValueError(f"fault onset must be a finite time >= 0 min, got {self.onset_min}")
        if not math.isfinite(self.magnitude):
            raise ValueError(f"fault magnitude must be finite, got {self.magnitude}")

    @property
    def unit(self) -> str:
        return KINDS[self.kind][0]


def parse(spec: str) -> tuple[str, float | None, float | None]:
    """Parse 'KIND[:MAGNITUDE][@ONSET_MIN]' into (kind, magnitude or None, onset or None)."""
    onset = magnitude = None
    body, _, at = spec.partition("@")
    kind, _, mag = body.partition(":")
    if kind not in KINDS:
        raise ValueError(f"unknown fault {kind!r}; choose from {', '.join(KINDS)}")
    try:
        if mag:
            magnitude = float(mag)
        if at:
            onset = float(at)
    except ValueError:
        raise ValueError(f"fault {spec!r}: expected KIND[:MAGNITUDE][@ONSET_MIN] with numbers") from None
    if onset is not None and not (math.isfinite(onset) and onset >= 0):
        raise ValueError(f"fault {spec!r}: onset must be >= 0 minutes")
    if magnitude is not None and not math.isfinite(magnitude):
        raise ValueError(f"fault {spec!r}: magnitude must be finite")
    return kind, magnitude, onset


def draw(kind: str, magnitude: float | None = None, onset_min: float | None = None, *, duration_min: float,
         rng: np.random.Generator) -> Fault:
    """A fault of ``kind``; a magnitude or onset left as None is drawn at random (onset in 20-70 % of the run)."""
    lo, hi = KINDS[kind][1]
    m = rng.uniform(lo, hi) if magnitude is None else magnitude
    t0 = rng.uniform(0.2, 0.7) * duration_min if onset_min is None else onset_min
    return Fault(kind, float(t0), float(m))


def rate_factor(faults: tuple[Fault, ...], kind: str, t_min: np.ndarray) -> np.ndarray:
    """exp(-m (t - t0)) for t >= t0 of the fault ``kind`` (1 before onset or without it); shape of t_min."""
    for f in faults:
        if f.kind == kind:
            return np.exp(-f.magnitude * np.maximum(np.asarray(t_min, dtype=float) - f.onset_min, 0.0))
    return np.ones_like(np.asarray(t_min, dtype=float))


def sensor_offset(faults: tuple[Fault, ...], sensor: str, t_min: np.ndarray) -> np.ndarray:
    """Additive corruption of the reading of ``sensor`` at times t_min (shape of t_min)."""
    t = np.asarray(t_min, dtype=float)
    out = np.zeros_like(t)
    for f in faults:
        if f.sensor != sensor or f.kind not in SENSOR_FAULTS:
            continue
        after = t >= f.onset_min
        out = out + np.where(after, f.magnitude if f.kind == "sensor_bias" else f.magnitude * (t - f.onset_min),
                             0.0)
    return out


def onset(faults: tuple[Fault, ...], kind: str) -> float:
    """Onset of the fault ``kind`` in minutes, inf when the run has none."""
    return next((f.onset_min for f in faults if f.kind == kind), math.inf)


def magnitude(faults: tuple[Fault, ...], kind: str) -> float:
    """Magnitude of the fault ``kind``, 0 when the run has none."""
    return next((f.magnitude for f in faults if f.kind == kind), 0.0)
