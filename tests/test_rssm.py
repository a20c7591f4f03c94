"""The RSSM's parts do what DreamerV3 says: shapes, resets, unimix, straight-through, KL balancing, free bits."""

import pytest
import torch

from worldmodel.config import ModelConfig
from worldmodel.model import latent
from worldmodel.model.loss import world_model_loss
from worldmodel.model.world_model import DataSpec, WorldModel

SMALL = dict(deter=32, hidden=32, embed=32, stoch=4, classes=5, encoder_units=32, decoder_units=32)


def _model(**kw):
    torch.manual_seed(0)
    return WorldModel(ModelConfig(**{**SMALL, **kw}), DataSpec((("a", 3), ("b", 2)), 2))


def _batch(B=3, T=7):
    g = torch.Generator().manual_seed(1)
    first = torch.zeros(B, T, dtype=torch.bool)
    first[:, 0] = True
    return {"obs": torch.randn(B, T, 5, generator=g), "action": torch.randn(B, T, 2, generator=g), "is_first": first}


@pytest.mark.parametrize("stochastic", ["categorical", "gaussian", "none"])
def test_observe_and_imagine_shapes_for_every_latent(stochastic):
    m = _model(stochastic=stochastic)
    b = _batch()
    out = m.observe(b["obs"], b["action"], b["is_first"])
    Z = m.cfg.z_size
    assert out["post"]["h"].shape == (3, 7, 32) and out["post"]["z"].shape == (3, 7, Z)
    assert out["kl"].shape == (3, 7) and out["pred"].shape == (3, 7, 5)
    start = {"h": out["post"]["h"][:, -1], "z": out["post"]["z"][:, -1]}
    im = m.imagine(start, torch.randn(3, 4, 2), samples=6)
    assert im["obs"].shape == (6, 3, 4, 5) and im["h"].shape == (6, 3, 4, 32)
    loss, metrics = world_model_loss(m, b)
    loss.backward()
    assert torch.isfinite(loss) and set(metrics) >= {"recon/a", "recon/b", "kl_dyn", "kl_rep", "loss"}


def test_sizes_come_from_the_config_not_constants():
    m = _model(stoch=3, classes=7)
    out = m.observe(*_batch().values())
    z = out["post"]["z"].reshape(3, 7, 3, 7)
    assert torch.allclose(z.sum(-1), torch.ones(3, 7, 3))  # one one-hot per variable, per sequence and step


def test_categorical_samples_are_one_hot_with_straight_through_gradients():
    m = _model()
    logits = torch.randn(10, 4 * 5, requires_grad=True)
    z = m.dynamics.sample(logits)
    values = z.detach()
    assert torch.all((values - values.round()).abs() < 1e-6) and torch.allclose(values.reshape(10, 4, 5).sum(-1),
                                                                                  torch.ones(10, 4))
    (z * torch.randn_like(z)).sum().backward()
    assert logits.grad is not None and logits.grad.abs().sum() > 0


def test_unimix_keeps_every_class_possible():
    m = _model(unimix=0.01)
    probs = latent.categorical_probs(torch.tensor([[100.0] + [-100.0] * 19]), m.cfg.stoch, m.cfg.classes,
                                    m.cfg.unimix)[1]
    assert probs.min().item() == pytest.approx(0.01 / 5, rel=1e-4)
    assert torch.allclose(probs.sum(-1), torch.ones(1, 4))


def test_is_first_resets_the_state_mid_sequence():
    m = _model()
    b = _batch(B=1, T=8)
    first = b["is_first"].clone()
    first[0, 4] = True
    with torch.no_grad():
        torch.manual_seed(3)
        joined = m.observe(b["obs"], b["action"], first, mode=True)
        fresh = m.observe(b["obs"][:, 4:], b["action"][:, 4:], b["is_first"][:, :4], mode=True)
    torch.testing.assert_close(joined["post"]["h"][:, 4:], fresh["post"]["h"])


def test_kl_balancing_sends_each_term_to_its_own_side():
    """kl_dyn trains only the prior head, kl_rep only the posterior side (free bits off to see the gradients).

    One step, so that h does not depend on earlier posterior samples (through which kl_dyn rightly reaches them).
    """
    from worldmodel.model.latent import sg

    for term, trained, frozen in (("kl_dyn", "prior_net", "post_net"), ("kl_rep", "post_net", "prior_net")):
        m = _model(free_nats=0.0)
        out = m.observe(*_batch(T=1).values())
        post, prior = out["post"]["post"], out["prior"]
        value = m.dynamics.kl(sg(post), prior) if term == "kl_dyn" else m.dynamics.kl(post, sg(prior))
        value.mean().backward()
        grad = lambda name: sum(p.grad.abs().sum().item() for p in getattr(m.dynamics, name).parameters()  # noqa
                                if p.grad is not None)
        assert grad(trained) > 0
        assert grad(frozen) == 0.0


def test_free_bits_clip_the_summed_kl():
    m = _model(free_nats=1e6, prior_recon=0.0)  # far above any KL: the clipped terms carry no gradient at all
    # (prior_recon off: its reconstruction from prior samples trains the prior too, tests/test_decoders.py)
    loss, metrics = world_model_loss(m, _batch())
    assert metrics["kl_dyn"] == pytest.approx(1e6)
    m.zero_grad()
    loss.backward()
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in m.dynamics.prior_net.parameters())


def test_any_batch_size_and_cuda_only_when_asked():
    m = _model()
    for B in (1, 5):
        out = m.observe(*_batch(B=B).values())
        assert out["pred"].shape[0] == B
    assert next(m.parameters()).device.type == "cpu"


@pytest.mark.parametrize("obs_loss", ["symlog_mse", "gaussian_nll"])
def test_group_weighting_gives_every_channel_the_same_share(obs_loss):
    """'groups': a group's summed loss times O / (G size); 'dims' leaves it alone. Groups of 3 and 2 in O = 5."""
    b = _batch()
    terms = {}
    for weighting in ("dims", "groups"):
        m = _model(obs_loss=obs_loss, recon_weighting=weighting)
        _, metrics = world_model_loss(m, b)
        terms[weighting] = metrics
    assert terms["groups"]["recon/a"] == pytest.approx(terms["dims"]["recon/a"] * 5 / (2 * 3), rel=1e-5)
    assert terms["groups"]["recon/b"] == pytest.approx(terms["dims"]["recon/b"] * 5 / (2 * 2), rel=1e-5)
    assert terms["groups"]["kl_dyn"] == pytest.approx(terms["dims"]["kl_dyn"], rel=1e-6)
    with pytest.raises(ValueError, match="recon_weighting"):
        ModelConfig(recon_weighting="fields")
