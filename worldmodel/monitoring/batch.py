"""The filter's traces of many whole runs at once, for calibration on hundreds of hours of normal operation.

``trace_runs`` gives every run the trace that ``filter.trace_run`` gives it alone (the same filter, the same prior
samples: step t of every run draws from (seed, t)), up to float rounding, but filters runs of equal length side
by side as one batch and decodes the K prior samples of a whole stretch of steps in one call. A run with a missing
or non-finite reading goes through ``trace_run`` (the filter fills the gaps step by step).
"""

from __future__ import annotations

import numpy as np
import torch

from worldmodel.model import latent
from .filter import MonitorConfig, Trace, _step_generator, trace_run

BATCH = 32
"""Runs filtered side by side."""
STEPS = 128
"""Steps whose prior samples are decoded in one call (bounds the memory: K x BATCH x STEPS decoder inputs)."""


def _samples(model, prior: torch.Tensor, samples: int, seed: int, t0: int):
    """(z, rows): K samples z (K, B, n, Z) from prior parameters (B, n, P) of steps t0 .. t0+n-1 of B runs, step
    t's random numbers from (seed, t), the same for every run (as ``filter.prior_samples`` draws them for one run);
    rows (K, B, n, S) the hot rows of a categorical z (None for other latents)."""
    cfg, dev = model.cfg, prior.device
    B, n, K = prior.shape[0], prior.shape[1], samples
    if cfg.stochastic == "none":
        return torch.tanh(prior).expand(K, B, n, -1), None
    if cfg.stochastic == "gaussian":
        mean, std = latent.gaussian(prior)
        eps = torch.stack([torch.randn(K, mean.shape[-1], generator=_step_generator(seed, t0 + i, dev.type),
                                       device=dev) for i in range(n)], 1)  # (K, n, Z)
        return mean + std * eps[:, None], None
    probs = latent.categorical_probs(prior, cfg.stoch, cfg.classes, cfg.unimix)[1]  # (B, n, S, C)
    S, C = probs.shape[-2:]
    u = torch.stack([latent.uniforms((K, S), probs, _step_generator(seed, t0 + i, dev.type))
                     for i in range(n)], 1)  # (K, n, S, 1)
    rows = latent.sample_index(probs.expand(K, B, n, S, C), u[:, None].expand(K, B, n, S, 1).contiguous()) + \
        latent.class_offsets(S, C, dev)
    return latent.one_hot(rows, S * C, probs), rows


@torch.no_grad()
def _trace_batch(model, obs: np.ndarray, action: np.ndarray, cfg: MonitorConfig,
                 device: str) -> list[Trace]:
    """Traces of B whole runs of equal length: obs (B, T, O), action (B, T, A), every reading present."""
    m = model
    o = torch.as_tensor(np.asarray(obs, np.float32), device=device)
    a = torch.as_tensor(np.asarray(action, np.float32), device=device)
    first = torch.zeros(o.shape[:2], dtype=torch.bool, device=device)
    first[:, 0] = True
    res = m.observe(o, a, first, state=None, mode=True)
    h, prior, a_prev, forecast = res["post"]["h"], res["prior"], res["a_prev"], res.get("forecast")
    K, T = cfg.samples, o.shape[1]
    means, variances = [], []
    for t0 in range(0, T, STEPS):
        sl = slice(t0, min(T, t0 + STEPS))
        z, rows = _samples(m, prior[:, sl], K, cfg.seed, t0)
        mean, var = m.prior_predictive(h[:, sl], None if a_prev is None else a_prev[:, sl], z,
                                       None if forecast is None else forecast[:, sl], rows)
        means.append(mean)
        variances.append(var)
    mean, var = torch.cat(means, 1), torch.cat(variances, 1)
    a_norm = m.norm_action(a)
    innovation = (a_norm - torch.cat([a_norm[:, :1], a_norm[:, :-1]], 1)).double().cpu().numpy()
    normed = m.norm_obs(o)
    resid = (normed - mean).double().cpu().numpy()
    pred = (mean * m.obs_std + m.obs_mean).double().cpu().numpy()
    recon = (normed - m.norm_obs(res["pred"])).double().cpu().numpy()
    kl, spread = res["kl"].double().cpu().numpy(), var.double().cpu().numpy()
    obs = np.asarray(obs, np.float64)
    return [Trace(kl[b], resid[b], spread[b], pred[b], innovation[b], recon[b], obs[b]) for b in range(len(o))]


def trace_runs(model, runs, cfg: MonitorConfig, device: str = "cpu", batch: int = BATCH,
               progress=None) -> list[Trace]:
    """The trace of every run [(obs (T_i, O), action (T_i, A))], in order. progress: callable(runs done)."""
    out: list[Trace | None] = [None] * len(runs)
    by_length: dict[int, list[int]] = {}
    for i, (obs, act) in enumerate(runs):
        if np.isfinite(obs).all() and np.isfinite(act).all() and len(obs):
            by_length.setdefault(len(obs), []).append(i)
        else:
            out[i] = trace_run(model, obs, act, cfg, device)
            if progress:
                progress(1)
    for n, idx in by_length.items():
        for k in range(0, len(idx), batch):
            part = idx[k:k + batch]
            traces = _trace_batch(model, np.stack([runs[i][0] for i in part]), np.stack([runs[i][1] for i in part]),
                                  cfg, device)
            for i, tr in zip(part, traces):
                out[i] = tr
            if progress:
                progress(len(part))
    return out
