"""Open-loop prediction: observe C steps of a run, imagine H steps under the recorded actions, compare.

Errors are normalised per observation dimension by the training split's variance, so 1.0 means "no better than
predicting the training mean" and the numbers of different channels add up meaningfully.

Action alignment (the recording holds the action of sample t from t to t + 1): the state after observing steps
0 .. C-1 has seen actions up to a_{C-2}; imagining steps C .. C+H-1 uses a_{C-1} .. a_{C+H-2}.
"""

from __future__ import annotations

import numpy as np
import torch

from worldmodel.data.loader import Episode
from worldmodel.model.world_model import WorldModel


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


def window_arrays(episodes: list[Episode], wins: list[tuple[int, int]], length: int) -> tuple[np.ndarray, np.ndarray]:
    """obs (N, length, O) and action (N, length, A) of the windows (episode index, start); float32, physical."""
    obs = np.stack([episodes[i].obs[s:s + length] for i, s in wins])
    action = np.stack([episodes[i].action[s:s + length] for i, s in wins])
    return obs, action


@torch.no_grad()
def rollout(model: WorldModel, obs: np.ndarray, action: np.ndarray, context: int, horizon: int, samples: int = 1,
            mode: bool = False, device: str = "cpu", per_sample_posterior: bool = False,
            chunk: int | None = None) -> np.ndarray:
    """Observe obs[:, :C], imagine H steps under action[:, C-1:C+H-1]: obs (N, >= C, O), action (N, >= C+H-1, A)
    physical units -> predictions (K, N, H, O) float32, physical units.

    per_sample_posterior: every one of the K samples filters the context with its own posterior samples (the full
    predictive distribution); otherwise one filtered state per window starts all K prior rollouts. chunk: at most
    this many sequences (windows x samples) per forward pass (None: all at once); sampling draws depend on it.
    """
    N = obs.shape[0]
    reps = samples if per_sample_posterior else 1
    per_pass = N if chunk is None else max(1, chunk // (samples if reps == 1 else reps))
    out = []
    for lo in range(0, N, per_pass):
        o = torch.as_tensor(obs[lo:lo + per_pass, :context], device=device)
        a = torch.as_tensor(action[lo:lo + per_pass, :context + horizon - 1], device=device)
        n = o.shape[0]
        if reps > 1:  # sample-major, so that row k * n + i is sample k of window i
            o, a = o.repeat(reps, 1, 1), a.repeat(reps, 1, 1)
        first = torch.zeros(o.shape[:2], dtype=torch.bool, device=device)
        first[:, 0] = True
        start = model.observe(o, a[:, :context], first, mode=mode)["state"]  # the transformer: its history too
        imagined = model.imagine(start, a[:, context - 1:context + horizon - 1], samples=samples // reps,
                                 mode=mode)["obs"]  # (K / reps, reps * n, H, O)
        out.append(imagined.reshape(samples, n, horizon, -1).cpu().numpy())
    return np.concatenate(out, 1)


@torch.no_grad()
def predict(model: WorldModel, episodes: list[Episode], context: int, horizon: int, per_run: int = 4,
            samples: int = 1, device: str = "cpu", mode: bool = False, per_sample_posterior: bool = False):
    """Returns (predictions (K, N, H, O), truth (N, H, O)) for N windows; numpy float32, physical units."""
    wins = windows(episodes, context + horizon, per_run)
    if not wins:
        raise ValueError(f"no run has {context + horizon} steps for context {context} + horizon {horizon}")
    obs, act = window_arrays(episodes, wins, context + horizon)
    pred = rollout(model, obs, act, context, horizon, samples=samples, device=device, mode=mode,
                   per_sample_posterior=per_sample_posterior)
    return pred, obs[:, context:]


def normalised_mse(pred: np.ndarray, truth: np.ndarray, std: np.ndarray) -> np.ndarray:
    """Mean over samples' mean prediction: ((mean_k pred - truth) / std)^2 -> (N, H, O)."""
    return ((pred.mean(0) - truth) / std) ** 2


def horizon_nmse(model: WorldModel, episodes: list[Episode], context: int, horizons, obs_std: np.ndarray,
                 device: str = "cpu", samples: int = 1) -> dict[int, float]:
    """Mean normalised MSE over windows and dimensions at each horizon h (1 = first imagined step) of the point
    prediction: the mode rollout (samples 1) or the mean of ``samples`` samples, each filtering the context with
    its own posterior samples (the predictive mean, as ``worldmodel evaluate`` scores it)."""
    return horizon_readings(model, episodes, context, horizons, obs_std, [], device, samples)["dims"]


def horizon_readings(model: WorldModel, episodes: list[Episode], context: int, horizons, obs_std: np.ndarray,
                     readings: list, device: str = "cpu", samples: int = 1) -> dict[str, dict[int, float]]:
    """``horizon_nmse`` per reading (:mod:`worldmodel.data.readings`): {"dims": the mean over dimensions,
    "readings": the mean over readings, each alike, and one entry per reading name} -> {h: value}."""
    from worldmodel.data.readings import squared_error

    pred, truth = predict(model, episodes, context, max(horizons), samples=samples, device=device,
                          mode=samples == 1, per_sample_posterior=samples > 1)
    out = {"dims": normalised_mse(pred, truth, obs_std).mean((0, 2))}
    if readings:
        by_reading = squared_error(pred.mean(0), truth, readings, np.asarray(obs_std, np.float64)).mean(0)  # (H, R)
        out["readings"] = by_reading.mean(-1)
        out.update({r.name: by_reading[:, j] for j, r in enumerate(readings)})
    return {k: {int(h): float(v[h - 1]) for h in horizons} for k, v in out.items()}
