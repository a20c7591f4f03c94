"""The fast path computes the model of the plain reference, to rounding: forward, every gradient, imagination.

fused.py's kernels (``_FusedObserve`` and its hand-written backward, ``imagine_categorical``) against the plain
per-step autograd loops of rssm.py (``RSSM.fused = False``), and fused.py's ``LatentLinear`` (one-hot z as
row sums, its own backward) against the dense first layer; small random float32 models, batch 1 and more, restarts
inside the sequences. Agreement is measured per tensor as max |fast - plain| / max |plain|.
"""

import pytest
import torch

from worldmodel.config import ModelConfig
from worldmodel.model.latent import one_hot
from worldmodel.model.loss import recon_loss
from worldmodel.model.rssm import RSSM
from worldmodel.model.world_model import DataSpec, WorldModel, _on_latent

TOL = 1e-5
"""Largest relative difference allowed; measured: below 1e-6 (a gradient scaled by 1.001 fails)."""

CASES = [  # (B, T, stoch, classes, mode)
    (1, 6, 3, 4, False),
    (3, 9, 4, 5, False),
    (2, 7, 2, 6, True),
]


def _close(fast: torch.Tensor, plain: torch.Tensor, name: str) -> None:
    assert fast.shape == plain.shape, name
    scale = float(plain.abs().max())
    err = float((fast - plain).abs().max())
    assert err <= TOL * scale + 1e-12, f"{name}: max |fast - plain| = {err:.3g}, {err / scale:.3g} relative"


def _model(stoch: int, classes: int) -> WorldModel:
    torch.manual_seed(0)
    cfg = ModelConfig(deter=16, hidden=12, embed=10, stoch=stoch, classes=classes, encoder_units=8,
                      decoder_units=8, free_nats=0.0)  # no free bits: every gradient path is live
    return WorldModel(cfg, DataSpec((("a", 3), ("b", 2)), 2, has_reward=True))


def _inputs(B: int, T: int, Z: int):
    g = torch.Generator().manual_seed(1)
    first = torch.zeros(B, T, dtype=torch.bool)
    first[:, 0] = True
    if B > 1:
        first[1, T // 2] = True  # a restart inside a sequence
    state = {"h": torch.randn(B, 16, generator=g), "z": one_hot(torch.randint(Z, (B, 1), generator=g), Z,
                                                                torch.zeros(0)), "a": torch.randn(B, 2, generator=g)}
    batch = {"obs": torch.randn(B, T, 5, generator=g), "action": torch.randn(B, T, 2, generator=g),
             "reward": torch.randn(B, T, generator=g), "is_first": first}
    weights = {"h": torch.randn(B, T, 16, generator=g), "z": torch.randn(B, T, Z, generator=g)}
    return batch, state, weights


def _run(fused: bool, monkeypatch, B, T, stoch, classes, mode, with_state: bool):
    """Forward values and gradients (of the parameters, observations, actions and the given state) of the world
    model's loss terms plus random projections of h and z, with the same random numbers for both paths."""
    monkeypatch.setattr(RSSM, "fused", fused)
    m = _model(stoch, classes)
    batch, state, weights = _inputs(B, T, m.cfg.z_size)
    leaves = {"obs": batch["obs"], "action": batch["action"]}
    if with_state:  # a chunk that continues from the state (no restart at step 0)
        leaves.update({f"state {k}": v for k, v in state.items()})
        batch["is_first"][:, 0] = False
    for v in leaves.values():
        v.requires_grad_(True)
    torch.manual_seed(3)
    out = m.observe(batch["obs"], batch["action"], batch["is_first"], state if with_state else None, mode=mode)
    assert ("FusedObserve" in type(out["post"]["h"].grad_fn).__name__) == fused  # the path under test ran
    kl_dyn, kl_rep = out["kl_terms"]
    loss = sum(recon_loss(m, out["raw"], batch["obs"]).values()) + kl_dyn.mean() + kl_rep.mean() \
        + (out["reward_raw"] - batch["reward"]).square().mean() \
        + (out["post"]["h"] * weights["h"]).sum() + (out["post"]["z"] * weights["z"]).sum()
    loss.backward()
    values = {"h": out["post"]["h"], "z": out["post"]["z"], "post": out["post"]["post"], "prior": out["prior"],
              "kl": out["kl"], "pred": out["pred"], "loss": loss}
    grads = {n: p.grad for n, p in m.named_parameters()}
    grads.update({n: v.grad for n, v in leaves.items()})
    return {k: v.detach() for k, v in values.items()}, grads


@pytest.mark.parametrize("with_state", [False, True])
@pytest.mark.parametrize("B,T,stoch,classes,mode", CASES)
def test_fused_observe_matches_the_plain_loop(monkeypatch, B, T, stoch, classes, mode, with_state):
    fast, fast_grads = _run(True, monkeypatch, B, T, stoch, classes, mode, with_state)
    plain, plain_grads = _run(False, monkeypatch, B, T, stoch, classes, mode, with_state)
    for name in plain:
        _close(fast[name], plain[name], name)
    assert fast_grads.keys() == plain_grads.keys()
    for name, grad in plain_grads.items():
        if grad is None:  # h0 without a restart
            assert fast_grads[name] is None and name == "dynamics.h0" and not (B > 1 or not with_state), name
            continue
        assert grad.abs().max() > 0, name  # every gradient is exercised
        _close(fast_grads[name], grad, f"gradient of {name}")


@pytest.mark.parametrize("B,T,stoch,classes,mode", CASES)
def test_fused_imagination_matches_the_plain_loop(monkeypatch, B, T, stoch, classes, mode):
    m = _model(stoch, classes)
    batch, _, _ = _inputs(B, T, m.cfg.z_size)
    with torch.no_grad():
        start = m.observe(batch["obs"], batch["action"], batch["is_first"], mode=True)["state"]
    action = torch.randn(B, 8, 2, generator=torch.Generator().manual_seed(2))
    runs = {}
    for fused in (True, False):
        monkeypatch.setattr(RSSM, "fused", fused)
        torch.manual_seed(4)
        traj = m.dynamics.imagine(start, m.norm_action(action), mode=mode)
        assert ("z_index" in traj) == fused  # the path under test ran
        torch.manual_seed(4)
        runs[fused] = {**traj, "obs": m.imagine(start, action, samples=2, mode=mode)["obs"]}
    for name in ("h", "z", "obs"):
        _close(runs[True][name], runs[False][name], name)


@pytest.mark.parametrize("rows", [1, 5])
def test_latent_linear_matches_the_dense_first_layer(rows):
    """``_on_latent`` with z's hot rows (``fused.LatentLinear``, and the chunked path without gradients) against the
    dense cat([h, z]) through the same mlp."""
    m = _model(4, 5)
    net = m.decoders["a"]
    g = torch.Generator().manual_seed(5)
    index = torch.randint(5, (rows, 3, 4), generator=g) + torch.arange(0, 20, 5)
    width = net[0][0].weight.shape[1] - 20  # h, and with decoder_action the previous action: [h, a] then z
    h0, z0 = torch.randn(rows, 3, width, generator=g), one_hot(index, 20, torch.zeros(0))
    dy = torch.randn(rows, 3, 3, generator=g)
    results = []
    for idx in (index, None):
        net.zero_grad()
        h, z = h0.clone().requires_grad_(True), z0.clone().requires_grad_(True)
        y = _on_latent(net, h, z, idx)
        (y * dy).sum().backward()
        with torch.no_grad():
            y_chunked = _on_latent(net, h, z, idx)
        results.append({"y": y.detach(), "y without gradients": y_chunked, "dh": h.grad, "dz": z.grad,
                        **{f"gradient of {n}": p.grad.clone() for n, p in net.named_parameters()}})
    fast, dense = results
    for name in dense:
        _close(fast[name], dense[name], name)
