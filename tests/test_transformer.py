"""The causal transformer dynamics: interface, causality, episode resets, sliding window, KV cache, training."""

import math

import numpy as np
import pytest
import torch

from worldmodel.config import ModelConfig
from worldmodel.data.loader import Episode
from worldmodel.model.loss import world_model_loss
from worldmodel.model.world_model import DataSpec, WorldModel
from worldmodel.evaluation.openloop import predict
from worldmodel.model.transformer import TransformerDynamics

E, A = 6, 2


def small(**kw) -> ModelConfig:
    base = dict(kind="transformer", deter=16, hidden=16, stoch=3, classes=4, embed=E, encoder_layers=1,
                encoder_units=16, decoder_layers=1, decoder_units=16, transformer_layers=2, transformer_heads=2,
                transformer_context=8)
    return ModelConfig(**{**base, **kw})


def dynamics(**kw) -> TransformerDynamics:
    torch.manual_seed(0)
    return TransformerDynamics(small(**kw), E, A).eval()


def inputs(B=3, T=10, seed=1):
    g = torch.Generator().manual_seed(seed)
    first = torch.zeros(B, T, dtype=torch.bool)
    first[:, 0] = True
    return torch.randn(B, T, E, generator=g), torch.randn(B, T, A, generator=g), first


@pytest.mark.parametrize("stochastic", ["categorical", "gaussian", "none"])
def test_shapes_and_batch_first_state(stochastic):
    dyn = dynamics(stochastic=stochastic)
    cfg = dyn.cfg
    P = {"categorical": cfg.z_size, "gaussian": 2 * cfg.z_size, "none": cfg.z_size}[stochastic]
    embed, action, first = inputs(B=3, T=11)  # longer than the context
    post, prior, last = dyn.observe(embed, action, first)
    assert post["h"].shape == (3, 11, 16) and post["z"].shape == (3, 11, cfg.z_size)
    assert post["post"].shape == prior.shape == (3, 11, P)
    assert dyn.kl(post["post"], prior).shape == (3, 11)
    assert all(v.shape[0] == 3 for v in last.values())
    assert last["k"].shape == last["v"].shape == (3, 2, 7, 16)
    for cache in (True, False):
        traj = dyn.imagine(last, torch.randn(3, 5, A), cache=cache)
        assert traj["h"].shape == (3, 5, 16) and traj["z"].shape == (3, 5, cfg.z_size)
        assert torch.isfinite(traj["h"]).all()


def test_causal():
    dyn, k = dynamics(), 4
    embed, action, first = inputs(T=10)
    changed = embed.clone()
    changed[:, k + 1:] += 3.0
    torch.manual_seed(5)
    a, _, _ = dyn.observe(embed, action, first)
    torch.manual_seed(5)
    b, _, _ = dyn.observe(changed, action, first)
    torch.testing.assert_close(a["h"][:, :k + 1], b["h"][:, :k + 1])
    torch.testing.assert_close(a["z"][:, :k + 1], b["z"][:, :k + 1])
    assert not torch.allclose(a["h"][:, k + 2:], b["h"][:, k + 2:])  # h_{t+1} sees z_t: the change matters


def test_is_first_resets_attention():
    dyn, k = dynamics(), 5
    embed, action, first = inputs(T=12)
    restart = first.clone()
    restart[:, k] = True
    post, _, _ = dyn.observe(embed, action, restart, mode=True)
    fresh, _, _ = dyn.observe(embed[:, k:], action[:, k:], first[:, k:], mode=True)
    torch.testing.assert_close(post["h"][:, k:], fresh["h"], atol=1e-5, rtol=1e-5)
    unreset, _, _ = dyn.observe(embed, action, first, mode=True)
    assert not torch.allclose(unreset["h"][:, k:], fresh["h"], atol=1e-3)
    # a reset in only one sequence of the batch leaves the others alone
    one = first.clone()
    one[0, k] = True
    mixed, _, _ = dyn.observe(embed, action, one, mode=True)
    torch.testing.assert_close(mixed["h"][0, k:], fresh["h"][0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(mixed["h"][1:], unreset["h"][1:])


def test_sliding_window_and_chunked_observe():
    dyn = dynamics()
    embed, action, first = inputs(T=24)  # three contexts long
    first[1, 13] = True
    full, prior, _ = dyn.observe(embed, action, first, mode=True)
    state, hs, priors = None, [], []
    for s in range(0, 24, 5):  # chunks of 5 carry the KV cache
        p, pr, state = dyn.observe(embed[:, s:s + 5], action[:, s:s + 5], first[:, s:s + 5], state, mode=True)
        hs.append(p["h"])
        priors.append(pr)
    torch.testing.assert_close(torch.cat(hs, 1), full["h"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(torch.cat(priors, 1), prior, atol=1e-5, rtol=1e-5)
    # one layer, context 8: h_t sees inputs u_{t-7} .. u_t, and e_0 enters first through u_1 = x_0
    one = dynamics(transformer_layers=1)
    changed = embed.clone()
    changed[:, 0] += 3.0
    a, _, _ = one.observe(embed, action, first, mode=True)
    b, _, _ = one.observe(changed, action, first, mode=True)
    torch.testing.assert_close(a["h"][:, 9:], b["h"][:, 9:])
    assert not torch.allclose(a["h"][:, 8], b["h"][:, 8])
    assert dyn.initial(3)["k"].shape == (3, 2, 7, 16)
    again, _, _ = dyn.observe(embed, action, first, dyn.initial(3), mode=True)
    torch.testing.assert_close(again["h"], full["h"])


def test_imagine_continues_the_sequence_and_cache_matches_recompute():
    dyn = dynamics()
    embed, action, first = inputs(T=13)
    first[2, 9] = True  # a reset inside the cached window of one sequence
    full, _, _ = dyn.observe(embed, action, first, mode=True)
    _, _, state = dyn.observe(embed[:, :12], action[:, :12], first[:, :12], mode=True)
    # h_12 depends on z_11 and a_11 only, so imagining one step from the state gives observe's h_12
    step = dyn.imagine(state, action[:, 11:12], mode=True)
    torch.testing.assert_close(step["h"][:, 0], full["h"][:, 12], atol=1e-5, rtol=1e-5)
    act = torch.randn(3, 20, A, generator=torch.Generator().manual_seed(3))  # longer than the context
    cached = dyn.imagine(state, act, mode=True, cache=True)
    recomputed = dyn.imagine(state, act, mode=True, cache=False)
    torch.testing.assert_close(cached["h"], recomputed["h"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(cached["z"], recomputed["z"])
    torch.manual_seed(7)
    s1 = dyn.imagine(state, act, cache=True)
    torch.manual_seed(7)
    s2 = dyn.imagine(state, act, cache=False)
    torch.testing.assert_close(s1["z"], s2["z"])
    fresh = dyn.imagine(dyn.initial(3), act, mode=True)
    torch.testing.assert_close(fresh["h"][:, 0], full["h"][:, 0], atol=1e-5, rtol=1e-5)  # the start token's h


def test_imagine_without_history_warns_and_runs():
    dyn = dynamics()
    embed, action, first = inputs()
    post, _, _ = dyn.observe(embed, action, first)
    with pytest.warns(UserWarning, match="no token history"):
        traj = dyn.imagine({"h": post["h"][:, -1], "z": post["z"][:, -1]}, torch.randn(3, 4, A))
    assert traj["h"].shape == (3, 4, 16)


def sine_episodes(n, T, seed):
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        act = rng.uniform(-1, 1, (T, 1)).astype(np.float32)
        phase = rng.uniform(0, 2 * math.pi)
        t = np.arange(T)
        x = np.sin(0.3 * t + phase)[:, None] + 0.5 * np.cumsum(act, 0) / np.sqrt(t + 1)[:, None]
        obs = np.concatenate([x, np.cos(0.3 * t + phase)[:, None]], 1) + 0.05 * rng.standard_normal((T, 2))
        eps.append(Episode(f"run{i}", obs.astype(np.float32), act))
    return eps


def open_loop_nmse(model, eps, context=8, horizon=8):
    """Normalised MSE of imagining ``horizon`` steps after observing ``context`` (mode=True)."""
    obs = torch.as_tensor(np.stack([e.obs for e in eps]))
    act = torch.as_tensor(np.stack([e.action for e in eps]))
    first = torch.zeros(obs.shape[:2], dtype=torch.bool)
    first[:, 0] = True
    with torch.no_grad():
        out = model.observe(obs[:, :context], act[:, :context], first[:, :context], mode=True)
        imagined = model.imagine(out["state"], act[:, context - 1:context + horizon - 1], mode=True)
    return float(((imagined["obs"][0] - obs[:, context:context + horizon]) ** 2).mean() / obs.var())


def test_training_reduces_loss_and_open_loop_error():
    torch.manual_seed(0)
    spec = DataSpec((("obs", 2),), 1)
    # no free bits, so the KL terms (the prior's prediction of z) are part of what has to improve
    model = WorldModel(small(deter=32, hidden=32, embed=16, encoder_units=32, decoder_units=32,
                             transformer_context=16, free_nats=0.0), spec)
    eps, held_out = sine_episodes(16, 16, seed=0), sine_episodes(16, 16, seed=9)
    batch = {"obs": torch.as_tensor(np.stack([e.obs for e in eps])),
             "action": torch.as_tensor(np.stack([e.action for e in eps])),
             "is_first": torch.zeros(16, 16, dtype=torch.bool)}
    batch["is_first"][:, 0] = True
    before = open_loop_nmse(model, held_out)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(250):
        loss, metrics = world_model_loss(model, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(metrics["loss"])
    first, last = np.mean(losses[:10]), np.mean(losses[-10:])
    assert np.isfinite(losses).all()
    assert last < 0.5 * first, (first, last)  # seeds 0-3: 0.61-0.70 -> 0.17-0.20
    after = open_loop_nmse(model, held_out)
    assert after < 0.3 and after < 0.5 * before, (before, after)  # seeds 0-3: ~1.2 -> 0.07-0.12


def test_world_model_and_openloop_predict():
    torch.manual_seed(0)
    model = WorldModel(small(), DataSpec((("obs", 2),), 1)).eval()
    eps = sine_episodes(2, 30, seed=1)
    pred, truth = predict(model, eps, context=8, horizon=12, per_run=2, samples=2, mode=False)
    assert pred.shape == (2, 4, 12, 2) and truth.shape == (4, 12, 2)
    assert np.isfinite(pred).all()
    obs = torch.as_tensor(np.stack([e.obs[:8] for e in eps]))
    act = torch.as_tensor(np.stack([e.action[:20] for e in eps]))
    first = torch.zeros(2, 8, dtype=torch.bool)
    first[:, 0] = True
    out = model.observe(obs, act[:, :8], first)
    imagined = model.imagine(out["state"], act[:, 7:19], samples=3)
    assert imagined["obs"].shape == (3, 2, 12, 2) and imagined["h"].shape == (3, 2, 12, 16)
