"""The world-model loss: reconstruction + KL balancing with free bits (DreamerV3).

    L = sum_groups recon  +  kl_dyn * max(free, KL(sg(q) || p))  +  kl_rep * max(free, KL(q || sg(p)))
        + reward + continue  [+ prior_recon * sum_groups recon of o_t decoded from z_t ~ p(z_t | h_t)]

The dynamics term trains the prior towards the (fixed) posterior; the representation term keeps the posterior
close to the (fixed) prior. Each KL is summed over the latent variables before the free-bits clip, then averaged
over batch and time. Reconstruction: symlog-MSE of the normalised channel group, summed over its dimensions, or a
Gaussian negative log-likelihood with a learned scale in the same space; with ``recon_weighting`` 'groups' each
group's sum is scaled by O / (G size), so that every group weighs the same whatever its width. A group decoded on a
principal basis (``decoder_basis``) is measured on its coefficients: the squared error of the normalised columns
within the basis' subspace.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .world_model import WorldModel, symlog
from . import latent


def recon_loss(model: WorldModel, raw: dict[str, torch.Tensor], obs: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per observation group, the mean over (B, T) of the loss summed over the group's dimensions (times
    O / (G size) with ``recon_weighting`` 'groups')."""
    targets = model.decoder_targets(obs)
    groups = model.spec.obs_groups
    out = {}
    for name, size in groups:
        y, pred = targets[name], raw[name]
        n = y.shape[-1]
        if model.cfg.obs_loss == "symlog_mse":
            out[name] = ((pred - y) ** 2).sum(-1).mean()
        else:
            mean, log_std = pred[..., :n], pred[..., n:].clamp(-5.0, 2.0)
            nll = 0.5 * ((y - mean) / log_std.exp()) ** 2 + log_std + 0.5 * math.log(2 * math.pi)
            out[name] = nll.sum(-1).mean()
        if model.cfg.recon_weighting == "groups":
            out[name] = out[name] * (model.spec.obs_size / (len(groups) * size))
    return out


def world_model_loss(model, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss and its named terms for a batch {"obs" (B, T, O), "action" (B, T, A), "is_first" (B, T),
    optional "reward" (B, T), "cont" (B, T)}: the anchored design's (:mod:`.anchored_loss`) or DreamerV3's."""
    if model.design == "anchored":
        from .anchored_loss import anchored_loss

        return anchored_loss(model, batch)
    out = model.observe(batch["obs"], batch["action"], batch["is_first"])
    post, prior = out["post"]["post"], out["prior"]
    cfg = model.cfg
    # categorical: both terms from one pass over the distributions, made by observe
    kl_dyn, kl_rep = out["kl_terms"] if "kl_terms" in out else latent.kl_terms(post, prior, cfg)
    free = cfg.free_nats if cfg.stochastic != "none" else 0.0
    terms = {f"recon/{k}": v for k, v in recon_loss(model, out["raw"], batch["obs"]).items()}
    if cfg.prior_recon > 0:  # the same observations decoded from prior samples (overshooting at distance 1)
        prior_terms = recon_loss(model, model.decode_prior(out), batch["obs"])
        terms.update({f"recon_prior/{k}": cfg.prior_recon * v for k, v in prior_terms.items()})
    terms["kl_dyn"] = torch.clamp(kl_dyn, min=free).mean()
    terms["kl_rep"] = torch.clamp(kl_rep, min=free).mean()
    loss = sum(v for k, v in terms.items() if k.startswith("recon")) \
        + cfg.kl_dyn * terms["kl_dyn"] + cfg.kl_rep * terms["kl_rep"]
    if "reward" in batch and model.reward_head is not None:
        terms["reward"] = ((out["reward_raw"] - symlog(batch["reward"])) ** 2).mean()
        loss = loss + terms["reward"]
    if "cont" in batch and model.cont_head is not None:
        terms["cont"] = F.binary_cross_entropy_with_logits(out["cont_logit"], batch["cont"])
        loss = loss + terms["cont"]
    metrics = {k: float(v.detach()) for k, v in terms.items()}
    metrics["kl"] = float(kl_dyn.detach().mean())
    metrics["kl_free_share"] = float((kl_dyn.detach() < free).float().mean())  # steps the free bits hold up
    metrics["loss"] = float(loss.detach())
    return loss, metrics
