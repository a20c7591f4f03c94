"""The anchored world model's loss: the filter's reconstruction and one-step forecast, balanced KL with free bits,
and open-loop imagination from filtered states (:mod:`.anchored`).

    L = kl_dyn * max(free, KL(sg(q) || p)) + kl_rep * max(free, KL(q || sg(p)))
        + recon + forecast + open_loop * open  [+ reward + continue]

One batch of B sequences of T steps: the filter runs over all T steps (posterior samples, measurements fed back);
at a start step s drawn per batch from ``anchor_start`` (torch's generator), every sequence branches off the
filter's state after step s - 1 into an imagined rollout to the end of the sequence (prior samples, its own
forecasts fed back, the recorded actions): the same weights, one time loop, the branch rows beside the filter's.
The gradient flows through the fed-back forecasts (the model sees and corrects its own errors) into the filtered
state the branch starts from.

Every error is a squared error e^2 of a coordinate (``AnchoredWorldModel.coords``), in one of the buckets
0 = reconstruction, 1 = horizon 1 (the filter's one-step forecast and the branch's first step), 2 = horizons 2-3,
... (``horizon_bucket``). It is measured against sigma^2, the running typical squared error of its bucket and
coordinate (an exponential average of the batches' medians), and enters through the pseudo-Huber function

    rho(x^2) = 2 delta^2 (sqrt(1 + x^2 / delta^2) - 1),   x^2 = e^2 / sigma^2       (delta = ``anchor_huber``)

quadratic for typical errors, linear beyond delta sigma: every reading and horizon weighs the same whatever its
units and level, and a runaway's errors, 100 times the typical ones, do not swamp the steady operation around it
(the mean squared error they dominate made the forecasts drift in steady runs: docs/results.md). Within a
bucket the coordinates of one reading share one unit (``reading_weight``); ``open`` is the mean over its buckets.
The loss is scale-free, so it does not fall as the model learns; the metrics ``mse/recon``, ``mse/forecast`` and
``mse/open`` (plain mean squared errors of the coordinates, averaged over readings) do.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from . import latent
from .anchored import LOSS_BUCKETS, AnchoredWorldModel, horizon_bucket
from .fused_branch import fused_branch
from .gru import gru_step_one_node
from .layers import block_one_node, mlp_one_node
from .world_model import symlog

SCALE_DECAY = 0.99
"""Per update, the weight of the running typical error's past (an exponential average over ~100 batches)."""


def draw_start(model: AnchoredWorldModel, T: int) -> int | None:
    """The branch start s for sequences of T steps, uniform over ``anchor_start`` (clipped to 2 .. T - 1) from
    torch's generator; None without open-loop training or for sequences too short."""
    lo, hi = model.cfg.anchor_start
    lo, hi = max(2, lo), min(hi, T - 1)
    if model.cfg.open_loop <= 0 or lo > hi:
        return None
    return int(torch.randint(lo, hi + 1, ()).item())


def imagine_branch(model: AnchoredWorldModel, f: dict, start: int, mode: bool = False) -> torch.Tensor:
    """The branch off the filter ``f`` (``AnchoredWorldModel.filter``'s output, with gradients) after step
    start - 1: the forecasts y^ (B, T - start, M) of steps start .. T - 1 under the recorded actions, prior
    samples z (mode: the prior's modes; straight-through only with ``anchor_branch_z_grad``), the forecasts (or,
    with ``anchor_feedback`` 'sample', the forecast plus a prior sample's innovation, its noise without gradient)
    fed back. With ``model.fused`` and forecasts fed back,
    the loop is fused_branch.py's kernel; the step-by-step loop below is its reference."""
    inp = f["inputs"]
    y, A1, A2 = inp["y"], inp["a1"], inp["a2"]
    T = y.shape[1]
    z_grad = model.cfg.anchor_branch_z_grad
    h, z, y1, y2 = f["h"][:, start - 1], f["z"][:, start - 1], y[:, start - 1], y[:, start - 2]
    if not z_grad:
        z = z.detach()
    feedback_forecast = model.cfg.anchor_feedback == "forecast"
    # the step as ``imagine`` takes it, each block one autograd node (layers.mlp_one_node, gru.gru_step_one_node)
    M = model.M
    W_lin = model.lin.weight
    lin_a = F.linear(torch.cat([A1[:, start:], A2[:, start:]], -1), W_lin[:, 2 * M:], model.lin.bias)  # (B, n, M)
    if model.fused and feedback_forecast and not model.cfg.anchor_forecast_obs:  # fused_branch.py: one node
        return fused_branch(model, h, z, y1, y2, lin_a, A1[:, start:], mode, z_grad)
    W_y1, W_y2 = W_lin[:, :M].t(), W_lin[:, M:2 * M].t()
    preds = []
    for k, t in enumerate(range(start, T)):
        a1 = A1[:, t]
        lin = torch.addmm(torch.addmm(lin_a[:, k], y1, W_y1), y2, W_y2)
        h = gru_step_one_node(model.gru, model.gru_norm, block_one_node(model.img_in, torch.cat([z, a1, y1], -1)),
                              h)
        z = model.sample(mlp_one_node(model.prior_net, h), mode)
        if not z_grad:
            z = z.detach()
        y_hat = lin + model.correction(mlp_one_node(model.forecast_head, model.head_input(h, a1, y1)))
        preds.append(y_hat)
        y2, y1 = y1, y_hat if feedback_forecast else y_hat + model.innovation(h, z, a1).detach()
    return torch.stack(preds, 1)


def _update_scale(model: AnchoredWorldModel, groups) -> torch.Tensor:
    """Fold this batch's median squared error per bucket and coordinate into the running scale, and the 90 %
    quantile of the absolute forecast errors into ``error_q90`` (horizon 1: the filter's one-step forecasts; longer:
    the branch's) (in training mode), and return sigma^2 (LOSS_BUCKETS, M), bias-corrected; buckets never seen
    are 1."""
    if model.training:
        with torch.no_grad():  # a bucket two groups share (horizon 1) takes their medians weighted by their rows
            total = torch.zeros_like(model.loss_scale)
            rows = torch.zeros(LOSS_BUCKETS, dtype=total.dtype, device=total.device)
            for e2, bucket in groups:
                for b in torch.unique(bucket).tolist():
                    chosen = e2[bucket == b]
                    total[b] += chosen.median(0).values * len(chosen)
                    rows[b] += len(chosen)
            seen = rows > 0
            med = total[seen] / rows[seen, None]
            model.loss_scale[seen] = SCALE_DECAY * model.loss_scale[seen] + (1 - SCALE_DECAY) * med
            q90 = torch.zeros_like(model.error_q90)  # of the open-loop branch's errors (and horizon 1's)
            for e2, bucket in groups[1:]:
                for b in torch.unique(bucket).tolist():
                    if b > 0 and not q90[b].any():  # horizon 1: the filter's one-step forecasts, every step
                        q90[b] = torch.quantile(e2[bucket == b].sqrt(), 0.9, dim=0)
            fresh = q90.sum(1) > 0
            model.error_q90[fresh] = SCALE_DECAY * model.error_q90[fresh] + (1 - SCALE_DECAY) * q90[fresh]
            model.loss_updates += 1
    n = max(1, int(model.loss_updates))
    sigma2 = model.loss_scale / (1 - SCALE_DECAY ** n)
    return torch.where(sigma2 > 0, sigma2, torch.ones_like(sigma2))


def anchored_loss(model: AnchoredWorldModel, batch: dict[str, torch.Tensor],
                  start: int | None = -1) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss and its named terms for a batch {"obs" (B, T, O), "action" (B, T, A), "is_first" (B, T): every
    sequence starts at step 0, optional "reward", "cont"}; start: the branch start (-1: ``draw_start``; None: no
    branch)."""
    cfg = model.cfg
    if bool(batch["is_first"][:, 1:].any()):
        raise ValueError("the anchored loss takes sequences that each start at step 0")
    y, a = model.coords(batch["obs"]), model.norm_action(batch["action"])
    B, T = y.shape[:2]
    start = draw_start(model, T) if start == -1 else start
    f = model.filter(y, a)
    H, Z, P, L, A1 = f["h"], f["z"], f["post"], f["lin"], f["inputs"]["a1"]
    branch = None if start is None else imagine_branch(model, f, start)
    prior = model.prior(H)
    kl_dyn, kl_rep = latent.kl_terms(P, prior, cfg, f["post_probs"])
    terms = {"kl_dyn": torch.clamp(kl_dyn, min=cfg.free_nats).mean(),
             "kl_rep": torch.clamp(kl_rep, min=cfg.free_nats).mean()}
    y_hat = model.forecast(H, A1, L, f["inputs"]["y1"])
    recon = y_hat + model.innovation(H, Z, A1)
    M = model.M
    rows = B * T
    groups = [(((recon - y) ** 2).reshape(rows, M), torch.zeros(rows, dtype=torch.long, device=y.device)),
              (((y_hat - y) ** 2).reshape(rows, M), torch.ones(rows, dtype=torch.long, device=y.device))]
    if branch is not None:
        k = horizon_bucket(torch.arange(1, T - start + 1, device=y.device)).repeat(B)
        groups.append((((branch - y[:, start:]) ** 2).reshape(-1, M), k))
    sigma2 = _update_scale(model, [(e.detach(), b) for e, b in groups])
    delta2 = cfg.anchor_huber ** 2
    means = []
    for e2, bucket in groups:
        x2 = e2 / sigma2[bucket]
        rho = (2 * delta2 * (torch.sqrt(1 + x2 / delta2) - 1) * model.reading_weight).sum(-1)
        count = torch.bincount(bucket, minlength=LOSS_BUCKETS).to(rho.dtype)
        per_bucket = torch.zeros(LOSS_BUCKETS, dtype=rho.dtype, device=rho.device).index_add_(0, bucket, rho)
        means.append((per_bucket, count))
    terms["recon"] = means[0][0][0] / means[0][1][0]
    terms["forecast"] = means[1][0][1] / means[1][1][1]
    loss = cfg.kl_dyn * terms["kl_dyn"] + cfg.kl_rep * terms["kl_rep"] + terms["recon"] + terms["forecast"]
    if branch is not None:
        per_bucket, count = means[2]
        seen = count > 0
        terms["open"] = (per_bucket[seen] / count[seen]).mean()
        loss = loss + cfg.open_loop * terms["open"]
    heads = model._heads(H, Z, A1)
    if "reward" in batch and "reward_raw" in heads:
        terms["reward"] = ((heads["reward_raw"] - symlog(batch["reward"])) ** 2).mean()
        loss = loss + terms["reward"]
    if "cont" in batch and "cont_logit" in heads:
        terms["cont"] = F.binary_cross_entropy_with_logits(heads["cont_logit"], batch["cont"])
        loss = loss + terms["cont"]
    metrics = {k: float(v.detach()) for k, v in terms.items()}
    readings = float(model.reading_weight.sum())
    for name, (e2, _) in zip(("recon", "forecast", "open"), groups):  # plain mean squared errors, per reading
        metrics[f"mse/{name}"] = float((e2.detach() * model.reading_weight).sum(-1).mean()) / readings
    metrics["kl"] = float(kl_dyn.detach().mean())
    metrics["kl_free_share"] = float((kl_dyn.detach() < cfg.free_nats).float().mean())  # held up by free bits
    metrics["loss"] = float(loss.detach())
    if start is not None:
        metrics["branch_start"] = start
    return loss, metrics
