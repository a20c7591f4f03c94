"""Unmeasured disturbances of the reactor: feed random walks, turbulent mixing events, catalyst deactivation spikes.

All disturbances are drawn per run before integration, as piecewise-constant sequences on the sample grid, from
the run's own random generator: the same seed gives the same disturbances whatever else is simulated alongside.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter


@dataclass(frozen=True)
class DisturbanceConfig:
    """Magnitudes and rates of the disturbances. ``enabled=False`` holds the feed at its nominal values."""

    enabled: bool = True
    """Whether any disturbance acts."""
    Tf_sigma_K: float = 1.5
    """Stationary standard deviation of the feed temperature's Ornstein-Uhlenbeck random walk, K."""
    Tf_tau_min: float = 20.0
    """Correlation time of the feed temperature random walk, min."""
    Caf_sigma_mol_per_L: float = 0.03
    """Stationary standard deviation of the feed concentration random walk, mol/L."""
    Caf_tau_min: float = 30.0
    """Correlation time of the feed concentration random walk, min."""
    mixing_rate_per_min: float = 0.05
    """Poisson rate of turbulent mixing events (short bursts of heat transfer), 1/min."""
    mixing_duration_min: float = 0.5
    """Mean duration of a mixing event (exponentially distributed), min."""
    mixing_UA_gain: float = 0.3
    """Largest fractional increase of UA during a mixing event (each event draws U(0.3, 1) of it)."""
    deactivation_rate_per_min: float = 0.02
    """Poisson rate of catalyst deactivation spikes, 1/min."""
    deactivation_depth: float = 0.3
    """Largest fractional drop of k0 at a deactivation spike (each spike draws U(0.3, 1) of it)."""
    deactivation_recovery_min: float = 1.0
    """Time constant of the recovery of k0 after a spike, min."""


def _ou(rng: np.random.Generator, steps: int, dt_min: float, sigma: float, tau_min: float) -> np.ndarray:
    """Stationary Ornstein-Uhlenbeck samples (steps,) with standard deviation sigma and correlation time tau."""
    a = np.exp(-dt_min / tau_min)
    eps = rng.standard_normal(steps)
    x0 = sigma * eps[0]
    y = lfilter([sigma * np.sqrt(1 - a * a)], [1.0, -a], eps[1:], zi=[a * x0])[0]
    return np.concatenate([[x0], y])


def _events(rng: np.random.Generator, steps: int, dt_min: float, rate_per_min: float) -> np.ndarray:
    """Indices of the sample intervals in which a Poisson event starts."""
    n = rng.poisson(rate_per_min * steps * dt_min)
    return np.sort(rng.integers(0, steps, size=n))


def sample(cfg: DisturbanceConfig, Tf_K: float, Caf_mol_per_L: float, steps: int, dt_min: float,
           rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Disturbance sequences for one run, each (steps,): Tf_K, Caf_mol_per_L, UA_factor, k_factor.

    Values hold over the sample interval [k dt, (k + 1) dt).
    """
    out = {
        "Tf_K": np.full(steps, Tf_K),
        "Caf_mol_per_L": np.full(steps, Caf_mol_per_L),
        "UA_factor": np.ones(steps),
        "k_factor": np.ones(steps),
    }
    if not cfg.enabled:
        return out
    out["Tf_K"] += _ou(rng, steps, dt_min, cfg.Tf_sigma_K, cfg.Tf_tau_min)
    out["Caf_mol_per_L"] = np.maximum(0.0, Caf_mol_per_L + _ou(rng, steps, dt_min, cfg.Caf_sigma_mol_per_L,
                                                                cfg.Caf_tau_min))
    t = np.arange(steps) * dt_min
    for k in _events(rng, steps, dt_min, cfg.mixing_rate_per_min):
        duration = rng.exponential(cfg.mixing_duration_min)
        gain = cfg.mixing_UA_gain * rng.uniform(0.3, 1.0)
        burst = (t >= t[k]) & (t < t[k] + max(duration, dt_min))
        out["UA_factor"][burst] += gain
    for k in _events(rng, steps, dt_min, cfg.deactivation_rate_per_min):
        depth = cfg.deactivation_depth * rng.uniform(0.3, 1.0)
        after = t >= t[k]
        out["k_factor"][after] *= 1.0 - depth * np.exp(-(t[after] - t[k]) / cfg.deactivation_recovery_min)
    return out
