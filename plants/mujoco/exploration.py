"""Open-loop exploration policies for the rigid-body plants (plants.mujoco.plants).

Each policy turns an action space and the episode's own random generator into the whole action sequence at once
(vectorised), so recording costs nothing per step and episode ``i`` depends only on its own seed:

- ``uniform``: independent draws, uniform within the bounds (a uniform index for a Discrete space);
- ``repeat``: the same, each draw held for ``repeat`` steps (action repeat; works on Discrete spaces too);
- ``ou``: Ornstein-Uhlenbeck noise, temporally correlated, in units of the half-range around the centre of the
  bounds: ``z[k+1] = z[k] - theta z[k] + sigma N(0, 1)`` (discrete time, per step), started from its stationary
  distribution, then ``a = clip(centre + half_range * z, minimum, maximum)``. Continuous (Box) spaces only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

POLICIES = ("uniform", "repeat", "ou")


@dataclass(frozen=True)
class ActionSpace:
    """A continuous box (shape, minimum, maximum) or a discrete space of ``n`` actions (shape (1,): the index)."""

    shape: tuple[int, ...]
    minimum: tuple[float, ...] = ()
    maximum: tuple[float, ...] = ()
    n: int | None = None
    dtype: str = "float64"
    """dtype the environment takes (float32 for most Gymnasium boxes); actions are rounded to it before use."""

    @property
    def discrete(self) -> bool:
        return self.n is not None

    @property
    def size(self) -> int:
        return int(np.prod(self.shape)) if self.shape else 1

    def describe(self) -> str:
        if self.discrete:
            return f"Discrete({self.n})"
        return f"Box(shape {self.shape}, minimum {list(self.minimum)}, maximum {list(self.maximum)})"

    def as_dict(self) -> dict:
        if self.discrete:
            return {"kind": "discrete", "n": self.n, "shape": [1]}
        return {"kind": "box", "shape": list(self.shape), "minimum": list(self.minimum),
                "maximum": list(self.maximum), "dtype": self.dtype}


@dataclass(frozen=True)
class PolicyConfig:
    """Policy name and parameters (recorded in each file's metadata)."""

    name: str = "uniform"
    repeat: int = 4
    theta: float = 0.15
    sigma: float = 0.3

    def __post_init__(self) -> None:
        if self.name not in POLICIES:
            raise ValueError(f"unknown policy {self.name!r}; choose one of {', '.join(POLICIES)}")
        if self.name == "repeat" and (int(self.repeat) != self.repeat or self.repeat < 1):
            raise ValueError(f"policy repeat needs an integer repeat >= 1, got {self.repeat}")
        if self.name == "ou" and not (0.0 < self.theta <= 1.0 and self.sigma >= 0.0):
            raise ValueError(f"policy ou needs 0 < theta <= 1 and sigma >= 0, got theta {self.theta}, "
                             f"sigma {self.sigma}")

    def params(self) -> dict:
        if self.name == "repeat":
            return {"repeat": int(self.repeat)}
        if self.name == "ou":
            return {"theta": float(self.theta), "sigma": float(self.sigma)}
        return {}


def check(policy: PolicyConfig, space: ActionSpace, plant: str = "this plant") -> None:
    """Raise ValueError (one line) when the policy cannot act on the action space."""
    if space.discrete:
        if policy.name == "ou":
            raise ValueError(f"policy 'ou' needs a continuous (Box) action space; {plant} has {space.describe()}: "
                             f"use uniform or repeat")
        return
    lo, hi = np.asarray(space.minimum, float), np.asarray(space.maximum, float)
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise ValueError(f"policy {policy.name!r} needs finite action bounds; {plant} has {space.describe()}")
    if (hi < lo).any():
        raise ValueError(f"{plant}: action maximum below minimum in {space.describe()}")


def actions(policy: PolicyConfig, space: ActionSpace, steps: int, rng: np.random.Generator) -> np.ndarray:
    """The whole action sequence (steps, size) float64, drawn from ``rng``; exactly what the plant is given."""
    check(policy, space)
    n = space.size
    if space.discrete:
        if policy.name == "repeat":
            draws = rng.integers(space.n, size=-(-steps // policy.repeat))
            idx = np.repeat(draws, policy.repeat)[:steps]
        else:
            idx = rng.integers(space.n, size=steps)
        return idx.astype(np.float64).reshape(steps, 1)
    lo = np.asarray(space.minimum, np.float64).reshape(-1)
    hi = np.asarray(space.maximum, np.float64).reshape(-1)
    if policy.name == "uniform":
        a = rng.uniform(lo, hi, size=(steps, n))
    elif policy.name == "repeat":
        draws = rng.uniform(lo, hi, size=(-(-steps // policy.repeat), n))
        a = np.repeat(draws, policy.repeat, axis=0)[:steps]
    else:
        a = _ou(policy.theta, policy.sigma, steps, n, rng)
        a = np.clip((hi + lo) / 2 + (hi - lo) / 2 * a, lo, hi)
    # what the environment actually receives (float32 for most Gymnasium boxes), so the record equals the input
    return a.astype(space.dtype).astype(np.float64)


def _ou(theta: float, sigma: float, steps: int, n: int, rng: np.random.Generator) -> np.ndarray:
    from scipy.signal import lfilter

    keep = 1.0 - theta
    stationary = sigma / np.sqrt(1.0 - keep * keep) if keep < 1.0 else sigma
    z0 = rng.normal(0.0, 1.0, size=n) * stationary
    noise = rng.normal(0.0, 1.0, size=(steps, n)) * sigma
    noise[0] = z0  # z[0] drawn from the stationary law, then z[k] = keep z[k-1] + sigma e[k]
    return lfilter([1.0], [1.0, -keep], noise, axis=0)
