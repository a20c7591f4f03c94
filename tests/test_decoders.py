"""The decoder options: the previous action as a decoder input (``decoder_action``) and a wide group decoded on a
principal basis of the training split (``decoder_basis``), on small random models and a tiny real campaign."""

import dataclasses

import numpy as np
import pytest
import torch

from worldmodel.config import DataConfig, ModelConfig, RunConfig, TrainConfig
from worldmodel.model.loss import recon_loss, world_model_loss
from worldmodel.model.rssm import RSSM
from worldmodel.model.world_model import DataSpec, WorldModel

SMALL = ModelConfig(deter=16, hidden=16, embed=16, stoch=4, classes=4, encoder_units=16, decoder_units=16,
                    design="dreamer")  # the dreamer design's decoders
SPEC = DataSpec((("s", 2), ("spec", 40)), 2)


def _batch(B=3, T=9, seed=1):
    g = torch.Generator().manual_seed(seed)
    first = torch.zeros(B, T, dtype=torch.bool)
    first[:, 0] = True
    first[1, 4] = True  # a restart inside a sequence
    return torch.randn(B, T, 42, generator=g), torch.randn(B, T, 2, generator=g), first


def test_decoders_read_the_action_the_state_was_formed_from():
    torch.manual_seed(0)
    m = WorldModel(dataclasses.replace(SMALL, decoder_action=True), SPEC).eval()
    obs, act, first = _batch()
    with torch.no_grad():
        out = m.observe(obs, act, first, mode=True)
    a = m.norm_action(act)
    prev = out["a_prev"]
    assert torch.equal(prev[:, 0], torch.zeros(3, 2)) and torch.equal(prev[1, 4], torch.zeros(2))
    assert torch.equal(prev[0, 1:], a[0, :-1]) and torch.equal(prev[1, 5:], a[1, 4:-1])
    # after a chunk, the next chunk's first step reads the chunk's last action
    with torch.no_grad():
        head = m.observe(obs[:, :5], act[:, :5], first[:, :5], mode=True)
        rest = m.observe(obs[:, 5:], act[:, 5:], first[:, 5:], state=head["state"], mode=True)
    torch.testing.assert_close(rest["a_prev"][:, 0], a[:, 4])
    torch.testing.assert_close(torch.cat([head["pred"], rest["pred"]], 1), out["pred"])
    # the decoded prediction depends on the action: change a_{t-1} only, and o_t's prediction moves
    act2 = act.clone()
    act2[0, 2] += 3.0
    with torch.no_grad():
        moved = m.observe(obs, act2, first, mode=True)["pred"]
    assert (moved[0, 3] - out["pred"][0, 3]).abs().max() > 1e-4
    # imagination: step k was formed from the k-th action given, which its decoder reads
    with torch.no_grad():
        img = m.imagine(out["state"], act[:, :4], samples=2, mode=True)
        feat = m.features(img["h"][0], img["z"][0], m.norm_action(act[:, :4]))
        again = m.to_physical(m.decode(feat))
    torch.testing.assert_close(again, img["obs"][0])


def test_decoder_action_fused_and_plain_paths_agree(monkeypatch):
    obs, act, first = _batch()
    out = {}
    for fused in (True, False):
        monkeypatch.setattr(RSSM, "fused", fused)
        torch.manual_seed(0)
        m = WorldModel(dataclasses.replace(SMALL, decoder_action=True), SPEC)
        torch.manual_seed(5)
        res = m.observe(obs, act, first)
        loss = sum(recon_loss(m, res["raw"], obs).values())
        loss.backward()
        out[fused] = (res["pred"].detach(), m.decoders["s"][0][0].weight.grad.clone())
    for a, b in zip(out[True], out[False]):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_basis_decoding_reconstructs_within_the_principal_subspace():
    torch.manual_seed(0)
    cfg = dataclasses.replace(SMALL, decoder_basis=3)
    m = WorldModel(cfg, SPEC)
    assert m.bases == ("spec",) and m.decoders["spec"][-1].out_features == 3 and m.decoders["s"][-1].out_features == 2
    rng = np.random.default_rng(0)
    # a spectrum of 3 latent components plus white noise, in physical units with an offset and a scale
    loadings = rng.standard_normal((3, 40))
    runs = [np.concatenate([rng.standard_normal((200, 2)), 5.0 + 2.0 * (rng.standard_normal((200, 3)) @ loadings
                                                                       + 0.01 * rng.standard_normal((200, 40)))],
                           1).astype(np.float32) for _ in range(3)]
    x = np.concatenate(runs)
    m.set_normalisation(x.mean(0), x.std(0), np.zeros(2), np.ones(2))
    m.fit_bases(runs)
    V = m.basis_spec.double()
    torch.testing.assert_close(V.T @ V, torch.eye(3, dtype=torch.float64), atol=1e-5, rtol=0)
    obs = torch.as_tensor(x[:50])
    targets = m.decoder_targets(obs)
    assert targets["spec"].shape == (50, 3)
    # decoding the exact coefficients gives the observation back, to its noise (3 components carry it all)
    back = m.to_physical({"s": targets["s"], "spec": targets["spec"]})
    rms = float((back[:, 2:] - obs[:, 2:]).pow(2).mean().sqrt())
    # the white noise is 0.02 per column (2.0 x 0.01); the basis is orthonormal in normalised units, so columns
    # of small spread pass their (relatively larger) noise on to the others: up to about twice it
    assert rms < 0.04, rms
    assert float(obs[:, 2:].std()) > 50 * rms  # the 3 latent components are all kept
    m2_only = WorldModel(dataclasses.replace(cfg, decoder_basis=2), SPEC)
    m2_only.set_normalisation(x.mean(0), x.std(0), np.zeros(2), np.ones(2))
    m2_only.fit_bases(runs)
    short = m2_only.to_physical(m2_only.decoder_targets(obs))
    assert float((short[:, 2:] - obs[:, 2:]).pow(2).mean().sqrt()) > 10 * rms  # 2 of 3: one component lost
    torch.testing.assert_close(back[:, :2], obs[:, :2], rtol=1e-5, atol=1e-5)
    # deterministic: the same runs give the same basis, signs included
    m2 = WorldModel(cfg, SPEC)
    m2.set_normalisation(x.mean(0), x.std(0), np.zeros(2), np.ones(2))
    m2.fit_bases(runs)
    assert torch.equal(m2.basis_spec, m.basis_spec)


def test_options_train_and_survive_the_checkpoint(tmp_path):
    """A tiny real campaign: both options on, trained, reloaded; the basis is the training split's."""
    from plants.reactor import campaign, sensors, simulate
    from worldmodel.data.loader import load
    from worldmodel.checkpoint import load_model
    from worldmodel.training.trainer import train

    data = tmp_path / "reactor"
    campaign.run_campaign(simulate.ReactorCampaign(steps=60, sensors=sensors.SensorConfig(n_wavelengths=64)), data,
                          runs=4, seed=2)
    cfg = RunConfig(dataclasses.replace(SMALL, decoder_action=True, decoder_basis=4),
                    DataConfig(validation_fraction=0.25),
                    TrainConfig(steps=6, batch=2, seq=16, warmup=2, context=8, horizons=(1, 5), validate_every=6,
                                checkpoint_every=6))
    d = load([data], cfg.data, cfg.train.seq)
    result = train(d, tmp_path / "m", cfg, progress=False, log=lambda s: None)
    assert np.isfinite(result["nmse_h5"]) and set(result["readings"]) == {r.name for r in d.readings}
    model, _ = load_model(tmp_path / "m" / "checkpoint.pt")
    assert model.bases == ("cstr_spectrum",)
    ref = WorldModel(cfg.model, d.spec)
    ref.set_normalisation(d.obs_mean, d.obs_std, d.act_mean, d.act_std)
    ref.fit_bases([ep.obs for ep in d.train])
    torch.testing.assert_close(model.basis_cstr_spectrum, ref.basis_cstr_spectrum)
    with pytest.raises(ValueError):
        ModelConfig(decoder_basis=-1)


def test_prior_reconstruction_trains_the_prior_through_its_samples():
    """prior_recon adds the observations decoded from prior samples to the loss; its gradient reaches the prior
    head, which the posterior's reconstruction never does (the prior is trained by the KL alone there)."""
    obs, act, first = _batch()
    batch = {"obs": obs, "action": act, "is_first": first}
    grads, losses = {}, {}
    for weight in (0.0, 1.0):
        torch.manual_seed(0)
        m = WorldModel(dataclasses.replace(SMALL, prior_recon=weight, free_nats=1e3), SPEC)  # KL clipped: no grad
        torch.manual_seed(7)
        loss, metrics = world_model_loss(m, batch)
        loss.backward()
        grads[weight] = m.dynamics.prior_net[0][0].weight.grad
        losses[weight] = metrics
    assert grads[0.0] is None or float(grads[0.0].abs().sum()) == 0.0
    assert float(grads[1.0].abs().sum()) > 0
    assert set(losses[1.0]) - set(losses[0.0]) == {"recon_prior/s", "recon_prior/spec"}
    assert losses[1.0]["recon/s"] == pytest.approx(losses[0.0]["recon/s"])
    extra = losses[1.0]["recon_prior/s"] + losses[1.0]["recon_prior/spec"]
    assert losses[1.0]["loss"] == pytest.approx(losses[0.0]["loss"] + extra, rel=1e-5)
