"""Coolant policies that excite the reactor's dynamics: constant, random steps (telegraph), sine sweep, PI control.

A policy moves the manipulated coolant variable (inlet temperature in K, or flow in L/min, see
``CSTRParams.manipulated``) within [low, high]. Open-loop policies are drawn per run as a sequence on the sample
grid; the PI controller closes the loop on the measured reactor temperature, batched over runs by :class:`PIBank`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KINDS = ("constant", "prbs", "sine", "pi")


@dataclass(frozen=True)
class PolicyConfig:
    """Which policy and its ranges. ``kind='mixed'`` draws one of ``KINDS`` per run (uniformly)."""

    kind: str = "mixed"
    """'constant', 'prbs' (random telegraph steps), 'sine' (sweep), 'pi' (temperature controller) or 'mixed'."""
    low: float | None = None
    """Lowest coolant input (K or L/min); None: the plant's default range."""
    high: float | None = None
    """Highest coolant input (K or L/min); None: the plant's default range."""
    hold_min: float = 5.0
    """Mean hold time of a telegraph level, min (exponentially distributed, at least one sample)."""
    sweep_period_start_min: float = 60.0
    """Period of the sine sweep at the start of the run, min."""
    sweep_period_end_min: float = 2.0
    """Period of the sine sweep at the end of the run, min."""
    setpoint_low_K: float = 315.0
    """Lowest reactor temperature set-point of the PI controller, K."""
    setpoint_high_K: float = 345.0
    """Highest reactor temperature set-point of the PI controller, K."""
    setpoint_hold_min: float = 15.0
    """Mean hold time of a PI set-point, min."""
    Kc: float = 1.5
    """PI gain, input units per K of temperature error (the loop is reverse-acting: hotter -> more cooling)."""
    tau_I_min: float = 4.0
    """PI integral time, min."""

    def __post_init__(self) -> None:
        if self.kind not in KINDS + ("mixed",):
            raise ValueError(f"unknown policy {self.kind!r}; choose from {', '.join(KINDS + ('mixed',))}")
        if self.low is not None and self.high is not None and not self.low < self.high:
            raise ValueError(f"policy range needs low < high, got {self.low} .. {self.high}")


DEFAULT_RANGE = {"coolant_inlet": (280.0, 300.0), "coolant_flow": (20.0, 200.0)}
"""Default range of the manipulated variable: coolant inlet temperature K, or coolant flow L/min."""


def input_range(cfg: PolicyConfig, manipulated: str) -> tuple[float, float]:
    lo, hi = DEFAULT_RANGE[manipulated]
    return (lo if cfg.low is None else cfg.low, hi if cfg.high is None else cfg.high)


def _telegraph(rng, steps, dt_min, hold_min, low, high) -> np.ndarray:
    out = np.empty(steps)
    k = 0
    while k < steps:
        n = max(1, int(round(rng.exponential(hold_min) / dt_min)))
        out[k:k + n] = rng.uniform(low, high)
        k += n
    return out


def open_loop(kind: str, cfg: PolicyConfig, manipulated: str, steps: int, dt_min: float,
              rng: np.random.Generator) -> np.ndarray:
    """Coolant input sequence (steps,) of an open-loop policy; for 'pi', the set-point sequence in K instead."""
    low, high = input_range(cfg, manipulated)
    if kind == "constant":
        return np.full(steps, rng.uniform(low, high))
    if kind == "prbs":
        return _telegraph(rng, steps, dt_min, cfg.hold_min, low, high)
    if kind == "sine":
        t = np.arange(steps) * dt_min
        duration = max(steps * dt_min, dt_min)
        f0, f1 = 1.0 / cfg.sweep_period_start_min, 1.0 / cfg.sweep_period_end_min
        phase = 2 * np.pi * (f0 * t + (f1 - f0) * t**2 / (2 * duration)) + rng.uniform(0, 2 * np.pi)
        mid, amp = (low + high) / 2, (high - low) / 2 * rng.uniform(0.5, 1.0)
        return mid + amp * np.sin(phase)
    if kind == "pi":
        return _telegraph(rng, steps, dt_min, cfg.setpoint_hold_min, cfg.setpoint_low_K, cfg.setpoint_high_K)
    raise ValueError(f"unknown policy {kind!r}")


class PIBank:
    """Discrete PI temperature controllers for a batch of runs (velocity-free positional form, anti-windup).

    u = u_bias - Kc (e + I / tau_I), e = T_measured - T_setpoint; the integral I stops while u is saturated.
    """

    def __init__(self, cfg: PolicyConfig, manipulated: str, u_bias: np.ndarray, dt_min: float):
        self.Kc, self.tau_I, self.dt = cfg.Kc, cfg.tau_I_min, dt_min
        self.low, self.high = input_range(cfg, manipulated)
        # more coolant flow cools like a lower inlet temperature: flip the sign for flow
        self.sign = 1.0 if manipulated == "coolant_inlet" else -(self.high - self.low) / 20.0
        self.u_bias = np.asarray(u_bias, dtype=float)
        self.integral = np.zeros_like(self.u_bias)

    def __call__(self, idx: np.ndarray, T_measured_K: np.ndarray, T_setpoint_K: np.ndarray) -> np.ndarray:
        """Coolant input (m,) of the controllers idx (m,) for their measured temperatures and set-points (m,)."""
        e = T_measured_K - T_setpoint_K
        integral = self.integral[idx]
        u_free = self.u_bias[idx] - self.sign * self.Kc * (e + (integral + e * self.dt) / self.tau_I)
        u = np.clip(u_free, self.low, self.high)
        self.integral[idx] = np.where(u == u_free, integral + e * self.dt, integral)
        return u
