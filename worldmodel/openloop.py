"""Open-loop prediction: observe C steps of a run, imagine H steps under the recorded actions, compare.

Errors are normalised per observation dimension by the training split's variance, so 1.0 means "no better than
predicting the training mean" and the numbers of different channels add up meaningfully.
"""

from __future__ import annotations

import numpy as np
import torch

from .data import Episode
from .model import WorldModel


def windows(episodes: list[Episode], length: int, per_run: int) -> list[tuple[int, int]]:
    """(episode index, start) of up to ``per_run`` evenly spaced windows of ``length`` steps in every run."""
    out = []
    for i, ep in enumerate(episodes):
        last = len(ep) - length
        if last < 0:
            continue
        for s in np.unique(np.linspace(0, last, per_run).round().astype(int)):
            out.append((i, int(s)))
    return out


@torch.no_grad()
def predict(model: WorldModel, episodes: list[Episode], context: int, horizon: int, per_run: int = 4,
            samples: int = 1, device: str = "cpu", mode: bool = False):
    """Returns (predictions (K, N, H, O), truth (N, H, O)) for N windows; numpy float32, physical units."""
    wins = windows(episodes, context + horizon, per_run)
    if not wins:
        raise ValueError(f"no run has {context + horizon} steps for context {context} + horizon {horizon}")
    obs = torch.as_tensor(np.stack([episodes[i].obs[s:s + context + horizon] for i, s in wins]), device=device)
    act = torch.as_tensor(np.stack([episodes[i].action[s:s + context + horizon] for i, s in wins]), device=device)
    first = torch.zeros(obs.shape[:2], dtype=torch.bool, device=device)
    first[:, 0] = True
    out = model.observe(obs[:, :context], act[:, :context], first[:, :context], mode=mode)
    start = out["state"]  # what the dynamics needs to go on (the transformer: its attention history too)
    # the state at t = C-1 saw a_{C-2}; imagining steps C .. C+H-1 needs a_{C-1} .. a_{C+H-2}
    imagined = model.imagine(start, act[:, context - 1:context + horizon - 1], samples=samples, mode=mode)
    return imagined["obs"].cpu().numpy(), obs[:, context:].cpu().numpy()


def normalised_mse(pred: np.ndarray, truth: np.ndarray, std: np.ndarray) -> np.ndarray:
    """Mean over samples' mean prediction: ((mean_k pred - truth) / std)^2 -> (N, H, O)."""
    return ((pred.mean(0) - truth) / std) ** 2


def horizon_nmse(model: WorldModel, episodes: list[Episode], context: int, horizons, obs_std: np.ndarray,
                 device: str = "cpu") -> dict[int, float]:
    """Mean normalised MSE over windows and dimensions at each horizon h (1 = first imagined step)."""
    pred, truth = predict(model, episodes, context, max(horizons), device=device, mode=True)
    err = normalised_mse(pred, truth, obs_std)
    return {int(h): float(err[:, h - 1].mean()) for h in horizons}
