"""The anchored world model: its special cases (ARX, persistence), the fused filter against the plain loop,
chunked filtering, imagination against filtering, the loss's branch, old checkpoints, and the design flag."""

import dataclasses

import numpy as np
import pytest
import torch

from worldmodel.config import ModelConfig, RunConfig, TrainConfig, run_config_from_dict, to_dict
from worldmodel.evaluation.baselines import ARX
from worldmodel.model.anchored import AnchoredWorldModel, horizon_bucket
from worldmodel.model.anchored_loss import anchored_loss, imagine_branch
from worldmodel.model.world_model import DataSpec, WorldModel
from worldmodel.data.loader import Episode

SMALL = ModelConfig(deter=24, hidden=24, embed=24, stoch=4, classes=5, encoder_units=24, decoder_units=24,
                    anchor_basis=3)
SPEC = DataSpec((("sensors", 2), ("spectrum", 40)), 1)


def _runs(n=6, T=80, seed=0):
    """Runs of a damped oscillator driven by a random action, seen by 2 sensors and a 40-channel 'spectrum'
    (two bands whose weights follow the state), with noise."""
    rng = np.random.default_rng(seed)
    bands = np.stack([np.exp(-0.5 * ((np.arange(40) - c) / 4.0) ** 2) for c in (12, 27)], 1)  # (40, 2)
    out = []
    for _ in range(n):
        x, v = rng.normal(), 0.0
        act = np.cumsum(rng.normal(0, 0.3, (T, 1)), 0).astype(np.float32)
        obs = np.zeros((T, 42), np.float32)
        for t in range(T):
            x, v = x + 0.1 * v, 0.95 * v - 0.1 * x + 0.1 * float(act[t - 1, 0] if t else 0.0)
            state = np.array([x, v])
            obs[t, :2] = state + rng.normal(0, 0.01, 2)
            obs[t, 2:] = bands @ np.array([1.0 + 0.3 * x, 0.5 + 0.2 * v]) + rng.normal(0, 0.005, 40)
        out.append((obs, act))
    return out


def _model(cfg=SMALL, runs=None, seed=0):
    torch.manual_seed(seed)
    runs = runs or _runs()
    m = AnchoredWorldModel(cfg, SPEC)
    obs = np.concatenate([o for o, _ in runs])
    act = np.concatenate([a for _, a in runs])
    m.set_normalisation(obs.mean(0), obs.std(0), act.mean(0), act.std(0))
    m.prepare(runs)
    return m, runs


def _batch(runs, T=40):
    obs = torch.as_tensor(np.stack([o[:T] for o, _ in runs]))
    act = torch.as_tensor(np.stack([a[:T] for _, a in runs]))
    first = torch.zeros(obs.shape[:2], dtype=torch.bool)
    first[:, 0] = True
    return obs, act, first


def test_an_untrained_model_forecasts_as_least_squares_arx_in_its_coordinates():
    """The forecast heads start at zero: the one-step forecast is the linear skip, ridge least squares of y_t on
    [y_{t-1}, y_{t-2}, a_{t-1}, a_{t-2}, 1] over the training runs, here refitted with numpy (the default Huber
    fit is the same least squares, reweighted: test_the_huber_skip_fit_ignores_a_burst_that_least_squares_follows)."""
    m, runs = _model(dataclasses.replace(SMALL, anchor_skip_fit="least_squares"))
    with torch.no_grad():
        ys = [m.coords(torch.as_tensor(o)).double().numpy() for o, _ in runs]
    us = [((a - m.act_mean.numpy()) / m.act_std.numpy()).astype(np.float64) for _, a in runs]
    X = np.concatenate([np.concatenate([y[1:-1], y[:-2], u[1:-1], u[:-2], np.ones((len(y) - 2, 1))], 1)
                        for y, u in zip(ys, us)])
    Y = np.concatenate([y[2:] for y in ys])
    d = X.shape[1]
    pen = np.sqrt(SMALL.anchor_ridge * len(X)) * np.eye(d)[:-1]
    theta = np.linalg.lstsq(np.concatenate([X, pen]), np.concatenate([Y, np.zeros((d - 1, Y.shape[1]))]),
                            rcond=None)[0]
    obs, act, first = _batch(runs)
    with torch.no_grad():
        out = m.observe(obs, act, first, mode=True)
    y, yhat = out["y"].double().numpy(), out["y_hat"].double().numpy()
    ours = np.concatenate([y[:, 1:-1], y[:, :-2]], -1)
    u = ((act.numpy() - m.act_mean.numpy()) / m.act_std.numpy()).astype(np.float64)
    rows = np.concatenate([ours, u[:, 1:-1], u[:, :-2], np.ones(ours.shape[:2] + (1,))], -1)
    np.testing.assert_allclose(yhat[:, 2:], rows @ theta, atol=2e-4)
    # its scale is the residual spread of that fit, and wide groups are k principal components
    assert m.M == 2 + 3 and m.coordinates_of(40) == 3 and m.coordinates_of(2) == 2
    np.testing.assert_allclose(m.scale.numpy(), np.maximum((Y - X @ theta).std(0), 1e-3), rtol=1e-4)


def test_the_huber_skip_fit_ignores_a_burst_that_least_squares_follows():
    """A transient on a few steps of one run (as a runaway's) pulls the least-squares skip off the dynamics of
    every other step; the Huber fit stays on them (its one-step residuals on the clean runs are smaller)."""
    runs = _runs()
    obs = runs[0][0].copy()
    obs[30:36, 0] += np.linspace(0, 40, 6, dtype=np.float32)  # sensor 0 runs away for 6 of 480 steps
    burst = [(obs, runs[0][1])] + runs[1:]
    fits = {}
    for fit in ("least_squares", "huber"):
        m, _ = _model(dataclasses.replace(SMALL, anchor_skip_fit=fit), burst)
        obs_b, act, first = _batch(runs[1:])
        with torch.no_grad():
            out = m.observe(obs_b, act, first, mode=True)
        fits[fit] = float(torch.median((out["y_hat"][:, 2:, 0] - out["y"][:, 2:, 0]).abs()))
    assert fits["huber"] < 0.5 * fits["least_squares"], fits
    with pytest.raises(ValueError, match="anchor_skip_fit"):
        dataclasses.replace(SMALL, anchor_skip_fit="l1")
    # the burst inflates the residuals' standard deviation; their MAD, the scale of the other steps, it does not
    scales = {kind: _model(dataclasses.replace(SMALL, anchor_skip_fit="huber", anchor_scale=kind), burst)[0].scale
              for kind in ("std", "mad")}
    assert scales["mad"][0] < 0.5 * scales["std"][0], scales
    with pytest.raises(ValueError, match="anchor_scale"):
        dataclasses.replace(SMALL, anchor_scale="iqr")


def test_the_forecast_head_can_read_the_last_coordinates():
    """anchor_forecast_obs: g reads y~_{t-1} besides (h_t, a_{t-1}), so the forecast moves with it at a fixed h;
    the open-loop branch then runs the step-by-step loop and trains the head's y~ columns."""
    m, runs = _model(dataclasses.replace(SMALL, anchor_forecast_obs=True))
    D, A, M = SMALL.deter, SPEC.action_size, m.M
    assert m.forecast_head[0][0].weight.shape[1] == D + A + M
    with torch.no_grad():
        m.forecast_head[-1].weight.normal_(0, 0.1)
    h, a1, lin = torch.zeros(2, D), torch.zeros(2, A), torch.zeros(2, M)
    y1 = torch.stack([torch.zeros(M), torch.ones(M)])
    f = m.forecast(h, a1, lin, y1)
    assert not torch.allclose(f[0], f[1])
    obs, act, first = _batch(runs)
    branch = imagine_branch(m, m.filter(m.coords(obs), m.norm_action(act)), 9)
    branch.square().sum().backward()
    assert m.forecast_head[0][0].weight.grad[:, D + A:].abs().sum() > 0


def test_persistence_is_a_special_case():
    """Theta = [I, 0, ...] and zero heads: every imagined step repeats the last observation (in the coordinate
    subspace of the wide group)."""
    m, runs = _model()
    M = m.M
    with torch.no_grad():
        m.lin.weight.zero_()
        m.lin.weight[:, :M] = torch.eye(M)
        m.lin.bias.zero_()
        obs, act, first = _batch(runs)
        st = m.observe(obs[:, :20], act[:, :20], first[:, :20], mode=True)["state"]
        imagined = m.imagine(st, act[:, 19:39], samples=3)["obs"]
        last = m.physical(m.coords(obs[:, 19]))
    torch.testing.assert_close(imagined, last[None, :, None].expand_as(imagined), atol=1e-4, rtol=0)


@pytest.mark.parametrize("skip_trainable, z_grad, correction", [(False, False, "linear"), (True, False, "linear"),
                                                                 (False, True, "linear"), (False, False, "symexp")])
def test_the_fused_branch_is_the_plain_loop(skip_trainable, z_grad, correction):
    """fused_branch.py's kernel and imagine_branch's step-by-step loop: the same forecasts (the same prior draws)
    and the same gradients of every parameter, through the fed-back forecasts (with ``anchor_branch_z_grad``, the
    prior's straight-through samples) and into the filtered state the branch starts from (heads and weights moved
    off their start)."""
    m, runs = _model(dataclasses.replace(SMALL, anchor_skip_trainable=skip_trainable, anchor_branch_z_grad=z_grad,
                                         anchor_correction=correction))
    with torch.no_grad():
        g = torch.Generator().manual_seed(3)
        for p in m.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=g))
    obs, act, first = _batch(runs)
    y, a = m.coords(obs), m.norm_action(act)
    outs = []
    for fused in (True, False):
        m.zero_grad()
        torch.manual_seed(5)
        f = m.filter(y, a)
        m.fused = fused
        branch = imagine_branch(m, f, 9)
        m.fused = True
        w = torch.linspace(-1, 1, branch.numel()).view_as(branch)
        ((branch * w).sum() + 0.1 * (branch ** 2).sum()).backward()
        outs.append((branch.detach(), {n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None}))
    torch.testing.assert_close(outs[0][0], outs[1][0], atol=1e-5, rtol=1e-4)
    assert set(outs[0][1]) == set(outs[1][1])
    assert ("lin.weight" in outs[0][1]) == skip_trainable
    assert ("prior_net.1.weight" in outs[0][1]) == z_grad  # the prior learns from the branch only through z
    for n in outs[0][1]:
        torch.testing.assert_close(outs[0][1][n], outs[1][1][n], atol=1e-4, rtol=1e-3, msg=n)


def test_the_innovation_head_sums_the_hot_rows_as_the_dense_layer_would():
    """``innovation`` takes the one-hot z as a sum of rows: the value and the gradients of the dense head."""
    m, _ = _model()
    with torch.no_grad():
        for p in m.innovation_head.parameters():
            p.add_(0.1 * torch.randn_like(p))
    h = torch.randn(3, 7, SMALL.deter, requires_grad=True)
    a1 = torch.randn(3, 7, 1)
    rows = torch.randint(0, SMALL.classes, (3, 7, SMALL.stoch))
    z = torch.nn.functional.one_hot(rows, SMALL.classes).float().flatten(-2).requires_grad_()
    grads = []
    for dense in (False, True):
        h.grad = z.grad = None
        m.zero_grad()
        out = m.scale * m.innovation_head(torch.cat([h, z, a1], -1)) if dense else m.innovation(h, z, a1)
        (out * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()
        grads.append([out.detach(), h.grad, z.grad] + [p.grad for p in m.innovation_head.parameters()])
    for got, want in zip(*grads):
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-4)


def test_the_fused_filter_is_the_plain_loop():
    """fused.py's kernel and the step-by-step loop: the same states, samples (the same uniforms) and gradients."""
    m, runs = _model()
    obs, act, first = _batch(runs)
    y, a = m.coords(obs), m.norm_action(act)
    outs = []
    for fused in (True, False):
        m.fused = fused
        m.zero_grad()
        torch.manual_seed(5)
        f = m.filter(y, a)
        loss = (f["h"] ** 2).mean() + (f["post"] * torch.linspace(-1, 1, f["post"].shape[-1])).mean() + \
            (m.innovation(f["h"], f["z"], f["inputs"]["a1"]) ** 2).mean()
        loss.backward()
        outs.append(({k: f[k].detach() for k in ("h", "z", "post")},
                     {n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None}))
    m.fused = True
    for k in outs[0][0]:
        torch.testing.assert_close(outs[0][0][k], outs[1][0][k], atol=1e-5, rtol=1e-4, msg=k)
    assert set(outs[0][1]) == set(outs[1][1])
    for n in outs[0][1]:
        torch.testing.assert_close(outs[0][1][n], outs[1][1][n], atol=1e-5, rtol=1e-3, msg=n)


def test_chunked_filtering_and_resets_match_one_pass():
    m, runs = _model()
    obs, act, first = _batch(runs)
    with torch.no_grad():
        whole = m.observe(obs, act, first, mode=True)
        head = m.observe(obs[:, :15], act[:, :15], first[:, :15], mode=True)
        rest = m.observe(obs[:, 15:], act[:, 15:], first[:, 15:], state=head["state"], mode=True)
        torch.testing.assert_close(torch.cat([head["kl"], rest["kl"]], 1), whole["kl"], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(torch.cat([head["pred"], rest["pred"]], 1), whole["pred"], atol=1e-4, rtol=1e-4)
        # a reset at step 15 (the plain loop) starts over as a fresh filter of the steps from there
        again = first.clone()
        again[:, 15] = True
        restarted = m.observe(obs, act, again, mode=True)
        fresh = m.observe(obs[:, 15:], act[:, 15:], first[:, 15:], mode=True)
        torch.testing.assert_close(restarted["pred"][:, 15:], fresh["pred"], atol=1e-4, rtol=1e-4)
        for t in (0, 7, 14):
            s = m.state_after(whole, t)
            part = m.observe(obs[:, :t + 1], act[:, :t + 1], first[:, :t + 1], mode=True)["state"]
            for k in s:
                torch.testing.assert_close(s[k], part[k], atol=1e-5, rtol=1e-5, msg=f"{k} at {t}")


def test_imagination_starts_from_the_filters_one_step_forecast_and_the_branch_is_imagination():
    m, runs = _model()
    with torch.no_grad():  # a trained-looking model: heads away from zero
        for head in (m.forecast_head, m.innovation_head):
            head[-1].weight.normal_(0, 0.3)
    obs, act, first = _batch(runs)
    C = 16
    with torch.no_grad():
        whole = m.observe(obs, act, first, mode=True)
        st = m.observe(obs[:, :C], act[:, :C], first[:, :C], mode=True)["state"]
        img = m.imagine(st, act[:, C - 1:C + 9], mode=True)
        torch.testing.assert_close(img["obs"][0, :, 0], whole["forecast"][:, C], atol=1e-4, rtol=1e-4)
        # the loss's branch: the same recursion (prior modes here) from the same filtered state
        f = m.filter(whole["y"], whole["inputs"]["a"], mode=True)
        for fused in (True, False):
            m.fused = fused
            branch = imagine_branch(m, f, C, mode=True)
            m.fused = True
            torch.testing.assert_close(m.physical(branch[:, :10]), img["obs"][0], atol=1e-4, rtol=1e-4)


def test_the_loss_trains_its_terms_and_resumes_its_scale():
    m, runs = _model()
    obs, act, first = _batch(runs)
    batch = {"obs": obs, "action": act, "is_first": first}
    m.train()
    loss, metrics = anchored_loss(m, batch, start=10)
    loss.backward()
    assert {"kl_dyn", "kl_rep", "recon", "forecast", "open", "mse/open", "branch_start"} <= set(metrics)
    assert all(np.isfinite(v) for v in metrics.values())
    # horizons 1..30 of the branch: buckets 0 (reconstruction) to 5 (16-31)
    assert int(m.loss_updates) == 1 and (m.loss_scale[:6] > 0).all() and (m.loss_scale[6:] == 0).all()
    # the skip stays its least-squares fit unless asked to train
    assert m.lin.weight.grad is None and m.forecast_head[-1].weight.grad.abs().sum() > 0
    trained, _ = _model(dataclasses.replace(SMALL, anchor_skip_trainable=True), runs)
    anchored_loss(trained, batch, start=10)[0].backward()
    assert trained.lin.weight.grad.abs().sum() > 0
    before = m.loss_scale.clone()
    m.eval()
    anchored_loss(m, batch, start=10)  # validation does not move the running scale
    torch.testing.assert_close(m.loss_scale, before)
    growth = m.error_growth(50)
    assert growth.shape == (50, m.M) and (growth >= 1).all() and (growth[0] == 1).all()
    _check_grow_errors(m)
    with pytest.raises(ValueError, match="start at step 0"):
        anchored_loss(m, {**batch, "is_first": torch.ones_like(first)})
    assert horizon_bucket(torch.tensor([1, 2, 3, 4, 7, 8, 63, 64, 500])).tolist() == [1, 2, 2, 3, 3, 4, 6, 7, 7]


def _check_grow_errors(m):
    """grow_errors scales a scalar column's error by its coordinate's ratio, a spectrum's error along one of its
    principal components by that component's, and leaves a spectrum's error off its components as it was."""
    H = 50
    with torch.no_grad():  # a growth that differs between the spectrum's components
        m.error_q90.copy_(1 + torch.arange(m.error_q90.shape[0] + 0.0)[:, None] * torch.linspace(0.5, 2, m.M))
    ratio = m.error_growth(H)
    assert ratio[-1, 0] > ratio[1, 0] > 1 and not np.allclose(ratio[-1, 2], ratio[-1, 3])
    std, P = m.obs_std.numpy().astype(np.float64), m.proj.numpy().astype(np.float64)
    scalar = np.zeros((H, SPEC.obs_size))
    scalar[:, 1] = 0.5 * std[1]
    np.testing.assert_allclose(m.grow_errors(scalar)[:, 1], 0.5 * std[1] * ratio[:, 1], rtol=1e-6)
    for j in (2, 3, 4):  # the spectrum's components
        along = np.tile(P[:, j] * std, (H, 1))
        np.testing.assert_allclose(m.grow_errors(along), along * ratio[:, j:j + 1], rtol=1e-5, atol=1e-9)
    rng = np.random.default_rng(0)
    off = rng.standard_normal(SPEC.obs_size) * np.r_[0, 0, np.ones(40)]
    off -= P @ (P.T @ off)  # no part along any coordinate
    off = np.tile(off * std, (H, 1))
    np.testing.assert_allclose(m.grow_errors(off), off, atol=1e-5 * np.abs(off).max())  # float32 basis


def test_the_design_flag_and_old_checkpoints():
    assert ModelConfig().design == "anchored"
    assert ModelConfig(kind="transformer").design == "dreamer" and ModelConfig(stochastic="gaussian").design == "dreamer"
    with pytest.raises(ValueError, match="anchored design"):
        ModelConfig(design="anchored", stochastic="none")
    with pytest.raises(ValueError, match="anchor_start"):
        ModelConfig(anchor_start=(1, 5))
    with pytest.raises(ValueError, match="bfloat16"):
        RunConfig(train=TrainConfig(precision="bfloat16"))
    old = to_dict(RunConfig(model=ModelConfig(design="dreamer")))
    del old["model"]["design"]  # a configuration saved before the field existed
    for k in [k for k in old["model"] if k.startswith("anchor") or k == "open_loop"]:
        del old["model"][k]
    assert run_config_from_dict(old).model.design == "dreamer"
    assert WorldModel(ModelConfig(), SPEC).cfg.design == "dreamer"
    # an anchored run saved before anchor_branch_z_grad existed had the branch's latent gradients: it resumes so
    new = to_dict(RunConfig())
    assert run_config_from_dict(new).model.anchor_branch_z_grad is False
    del new["model"]["anchor_branch_z_grad"]
    assert run_config_from_dict(new).model.anchor_branch_z_grad is True
    # and one saved before the Huber skip was the default, or before anchor_scale, had the least-squares skip
    assert (ModelConfig().anchor_skip_fit, ModelConfig().anchor_scale) == ("huber", "std")
    new = to_dict(RunConfig())
    del new["model"]["anchor_skip_fit"], new["model"]["anchor_scale"]
    old_skip = run_config_from_dict(new).model
    assert (old_skip.anchor_skip_fit, old_skip.anchor_scale) == ("least_squares", "std")


def test_the_one_node_straight_through_sample_is_latents_sample():
    cfg = ModelConfig(stoch=6, classes=7)
    logits = torch.randn(5, 3, 42, requires_grad=True)
    weights = torch.randn(5, 3, 42)
    from worldmodel.model import latent
    got = []
    for fn in (latent.sample, latent.sample_straight_through):
        torch.manual_seed(2)
        z = fn(logits, cfg)
        (grad,) = torch.autograd.grad((z * weights).sum(), logits)
        got.append((z.detach(), grad))
    torch.testing.assert_close(got[0][0], got[1][0], atol=1e-6, rtol=0)
    torch.testing.assert_close(got[0][1], got[1][1], atol=1e-6, rtol=1e-5)
    assert torch.equal(got[1][0].unflatten(-1, (6, 7)).sum(-1), torch.ones(5, 3, 6))  # exactly one-hot
    mode = latent.sample_straight_through(logits, cfg, mode=True)
    assert torch.equal(mode.unflatten(-1, (6, 7)).argmax(-1), logits.unflatten(-1, (6, 7)).argmax(-1))


def test_a_checkpoint_from_before_the_designs_loads_as_the_dreamer_design(tmp_path):
    """A checkpoint whose configuration has no design (and none of the anchored fields) was made by the DreamerV3
    model: it loads as it and predicts what it predicted."""
    from worldmodel.config import DataConfig
    from worldmodel import checkpoint
    from worldmodel.checkpoint import load_model

    m = WorldModel(dataclasses.replace(SMALL, design="dreamer"), SPEC)
    cfg = to_dict(RunConfig(model=dataclasses.replace(SMALL, design="dreamer"), data=DataConfig()))
    for k in [k for k in cfg["model"] if k == "design" or k.startswith("anchor") or k == "open_loop"]:
        del cfg["model"][k]
    checkpoint.save(tmp_path / "old.pt", {"model": m.state_dict(), "config": cfg, "step": 0,
                                          "data": {"spec": SPEC.to_dict()}})
    loaded, state = load_model(tmp_path / "old.pt")
    assert type(loaded).__name__ == "WorldModel" and loaded.cfg.design == "dreamer"
    for k, v in m.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[k], v)


def test_the_one_node_blocks_are_the_recorded_ones():
    """layers.mlp_one_node and gru.gru_step_one_node: the values and gradients of the op-by-op versions."""
    from worldmodel.model.gru import GRUCell, gru_step_one_node
    from worldmodel.model.layers import mlp, mlp_one_node

    torch.manual_seed(0)
    net = mlp(7, 5, 2, 11)
    gru, norm = torch.nn.Linear(6 + 4, 12, bias=False), torch.nn.LayerNorm(12)
    with torch.no_grad():
        norm.weight.normal_(1, 0.2)
        norm.bias.normal_(0, 0.2)
    x, xg, h = torch.randn(9, 7), torch.randn(9, 6), torch.randn(9, 4)
    params = [*net.parameters(), gru.weight, norm.weight, norm.bias]
    got = []
    for one_node in (False, True):
        xi, xgi, hi = (v.clone().requires_grad_() for v in (x, xg, h))
        y = mlp_one_node(net, xi) if one_node else net(xi)
        h2 = gru_step_one_node(gru, norm, xgi, hi) if one_node else \
            GRUCell(gru.weight, norm.weight, norm.bias, norm.eps)(xgi, hi)
        loss = (y * torch.arange(5.0)).sum() + (h2 * torch.linspace(-1, 2, 4)).sum()
        grads = torch.autograd.grad(loss, [xi, xgi, hi, *params])
        got.append((y.detach(), h2.detach(), grads))
    torch.testing.assert_close(got[0][0], got[1][0])
    torch.testing.assert_close(got[0][1], got[1][1])
    for a, b in zip(got[0][2], got[1][2]):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


def test_evaluates_noise_is_scaled_along_a_spectrums_components():
    """evaluate's one-step noise (``observation_noise``) in the model's ``error_basis``: a spectrum's errors that are
    rare and large along its leading component (a fault's) widen it there no more than their 90 % quantile, where a
    scale per column (white noise hides them there) leaves it twice too wide."""
    from worldmodel.evaluation.evaluate import observation_noise

    m, _ = _model()
    B, P = m.error_basis(), m.proj.numpy().astype(np.float64)
    np.testing.assert_allclose(B.T @ B, np.eye(SPEC.obs_size), atol=1e-6)
    np.testing.assert_allclose(B[:, :m.M], P, atol=1e-6)
    rng = np.random.default_rng(0)
    n = 4000
    lead = P[:, 2]  # the spectrum's leading component, in normalised columns
    size = np.where(rng.random(n) < 0.05, 20.0, 0.3) * rng.standard_normal(n)
    errors_n = 0.2 * rng.standard_normal((n, SPEC.obs_size)) + size[:, None] * lead
    std = m.obs_std.numpy().astype(np.float64)
    q90 = np.quantile(np.abs(errors_n @ lead), 0.9)
    eps = rng.standard_normal((20000, SPEC.obs_size)).astype(np.float32)
    along = {}
    for name, basis in (("components", B), ("columns", np.eye(SPEC.obs_size))):
        noise = observation_noise(errors_n * std, std, basis, eps)
        along[name] = np.quantile(np.abs((noise / std) @ lead), 0.9) / q90
        # a scalar column is scaled alike either way: its 90 % quantile matched
        assert np.quantile(np.abs(noise[:, 0] / std[0]), 0.9) == pytest.approx(
            np.quantile(np.abs(errors_n[:, 0]), 0.9), rel=0.05)
    assert 0.85 < along["components"] < 1.15 and along["columns"] > 2, along
