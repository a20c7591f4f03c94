"""Counterfactuals: fork a run's posterior state at one step and imagine alternative action sequences.

:func:`whatif` observes steps 0..at of a run (the posterior mode, as ``rollout.filter_run``), then imagines H steps
under every action sequence (:func:`parse_actions`), K samples each, with the same random numbers for every
sequence, so that the sequences differ only by their actions. Shapes: T steps, O observation columns, A action
size, S sequences, H horizon, K samples, Q quantiles.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import torch

from worldmodel.errors import DataError
from .rollout import RolloutConfig, filter_run, imagine_from, quantiles

_SPEC = re.compile(r"^(recorded|hold|const|step|offset|ramp)(?::([^@]+))?(?:@(\d+))?$")


def parse_actions(spec: str, recorded: np.ndarray, at: int, horizon: int) -> np.ndarray:
    """The action sequence (H, A) that SPEC gives for imagined steps at + 1 .. at + H, from the recorded actions
    (T, A) of the run (held after its last step). Raises ValueError for a bad SPEC.

    SPEC: ``recorded``; ``hold`` (the action at the fork step held); ``const:V``; ``step:D[@K]`` (the fork step's
    action, plus D from imagined step K on); ``offset:D`` (recorded plus D); ``ramp:D`` (the fork step's action plus
    D per step). V, D: one value for all action dimensions or one per dimension, comma-separated, action units.
    """
    m = _SPEC.match(spec.strip())
    if not m:
        raise ValueError(f"bad action spec {spec!r}: expected recorded, hold, const:V, step:D[@K], offset:D or ramp:D")
    kind, values, delay = m.group(1), m.group(2), m.group(3)
    A = recorded.shape[1]
    if (values is None) != (kind in ("recorded", "hold")) or (delay is not None and kind != "step"):
        raise ValueError(f"bad action spec {spec!r}: {kind} takes "
                         + ("no value" if kind in ("recorded", "hold") else "a value") + ("" if kind == "step"
                                                                                      else " and no @K"))
    v = np.zeros(A)
    if values is not None:
        try:
            parts = [float(x) for x in values.split(",")]
        except ValueError:
            raise ValueError(f"bad action spec {spec!r}: {values!r} is not a number list") from None
        if len(parts) not in (1, A) or not np.isfinite(parts).all():
            raise ValueError(f"bad action spec {spec!r}: give 1 or {A} finite values")
        v = np.broadcast_to(np.asarray(parts, np.float64), (A,))
    j = np.arange(horizon)[:, None]
    rec = recorded[np.minimum(at + j[:, 0], len(recorded) - 1)]
    fork = np.broadcast_to(recorded[at], (horizon, A))
    if kind == "recorded":
        return rec.copy()
    if kind == "hold":
        return fork.copy()
    if kind == "const":
        return np.broadcast_to(v, (horizon, A)).copy()
    if kind == "offset":
        return rec + v
    if kind == "ramp":
        return fork + v * (j + 1)
    return fork + v * (j >= int(delay or 0))


@dataclass
class WhatIf:
    name: str
    at: int
    specs: list[str]
    actions: np.ndarray
    """(S, H, A): each spec's actions for imagined steps at + 1 .. at + H."""
    quantiles: np.ndarray
    """(Q, S, H + 1, O) float32; [:, s, 0] is the reconstruction at the fork step."""
    mean: np.ndarray
    """(S, H + 1, O)."""


@torch.no_grad()
def whatif(model, obs: np.ndarray, action: np.ndarray, at: int, specs: list[str], cfg: RolloutConfig,
           name: str = "") -> WhatIf:
    """Observe steps 0..at, then imagine H steps under every spec's actions, K samples each, each spec after
    ``torch.manual_seed(SeedSequence([seed, at]))``: the same random numbers for every spec."""
    if not 0 <= at <= len(obs) - 1:
        raise DataError(f"--at {at} is outside the run's steps 0..{len(obs) - 1}")
    acts = np.stack([parse_actions(s, action, at, cfg.horizon) for s in specs])
    filtered = filter_run(model, obs[:at + 1], action[:at + 1], [at])
    state = filtered["states"][0]
    K = cfg.samples
    traj = np.stack([imagine_from(model, state, a[None], K, cfg.seed, at)[:, 0] for a in acts], 1)  # (K, S, H, O)
    start = np.broadcast_to(filtered["pred"][at], (K, len(specs), 1, traj.shape[-1]))
    traj = np.concatenate([start, traj], 2)
    return WhatIf(name, at, list(specs), acts, quantiles(traj, cfg.quantiles).astype(np.float32), traj.mean(0))
