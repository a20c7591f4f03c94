"""bfloat16 matmul operands (mixed precision) compute the same model as float32, to bfloat16 rounding."""

import pytest
import torch

from worldmodel.config import ModelConfig, TrainConfig
from worldmodel.model.loss import world_model_loss
from worldmodel.model.world_model import DataSpec, WorldModel

SIZES = dict(deter=64, hidden=64, embed=64, stoch=8, classes=8, encoder_units=64, decoder_units=64)


def _pair(**kw):
    models = []
    for precision in ("float32", "bfloat16"):
        torch.manual_seed(0)
        models.append(WorldModel(ModelConfig(**{**SIZES, **kw}), DataSpec((("a", 3), ("b", 2)), 2),
                                 ).set_precision(precision))
    return models


def _batch(B=4, T=12):
    g = torch.Generator().manual_seed(1)
    first = torch.zeros(B, T, dtype=torch.bool)
    first[:, 0] = True
    first[1, 5] = True  # a restart inside the sequence
    return {"obs": torch.randn(B, T, 5, generator=g), "action": torch.randn(B, T, 2, generator=g), "is_first": first}


def _cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.nn.functional.cosine_similarity(a.flatten(), b.flatten(), 0))


@pytest.mark.parametrize("kind", ["rssm", "transformer"])
def test_bfloat16_loss_and_gradients_match_float32(kind):
    m32, m16 = _pair(kind=kind)
    batch = _batch()
    results = []
    for m in (m32, m16):
        torch.manual_seed(3)  # the same samples of z
        loss, _ = world_model_loss(m, batch)
        loss.backward()
        results.append((float(loss.detach()), {n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None}))
    (l32, g32), (l16, g16) = results
    assert l16 == pytest.approx(l32, rel=0.02)
    assert g32.keys() == g16.keys()
    for name in g32:
        if g32[name].norm() > 1e-6:
            assert _cosine(g32[name], g16[name]) > 0.98, name
    assert any(not torch.equal(g32[n], g16[n]) for n in g32)  # bfloat16 was actually used


def test_bfloat16_imagination_follows_float32():
    m32, m16 = _pair()
    b = _batch()
    with torch.no_grad():
        start = m32.observe(b["obs"], b["action"], b["is_first"], mode=True)["state"]
        actions = torch.randn(4, 6, 2)
        a = m32.imagine(start, actions, mode=True)
        c = m16.imagine(start, actions, mode=True)
    assert not torch.equal(a["h"], c["h"])
    # the argmax latents agree almost everywhere, the states and decoded observations closely
    agree = (a["z"].argmax(-1) == c["z"].argmax(-1)).float().mean()
    assert agree > 0.9
    assert float((a["h"] - c["h"]).abs().mean()) < 0.05
    assert float((a["obs"] - c["obs"]).abs().mean()) < 0.05 * float(a["obs"].abs().mean() + 1)


def test_precision_is_checked():
    with pytest.raises(ValueError, match="precision"):
        TrainConfig(precision="float16")
    with pytest.raises(ValueError, match="precision"):
        _pair()[0].set_precision("half")


def test_auto_is_bfloat16_only_on_a_cpu_with_amx():
    from worldmodel.model.precision import cpu_has_amx, resolve_precision

    assert TrainConfig().precision == "auto"
    assert resolve_precision("auto", "cuda") == "float32" and resolve_precision("auto", "cuda:1") == "float32"
    dreamer = ModelConfig(design="dreamer")  # the default size; the anchored design computes in float32
    assert resolve_precision("auto", "cpu", dreamer) == ("bfloat16" if cpu_has_amx() else "float32")
    assert resolve_precision("auto", "cpu") == "float32"
    assert resolve_precision("auto", "cpu", ModelConfig(**SIZES)) == "float32"  # too small to gain
    assert resolve_precision("float32", "cpu") == "float32" and resolve_precision("bfloat16", "cuda") == "bfloat16"
    m = WorldModel(dreamer, DataSpec((("a", 3),), 2)).set_precision("auto")
    assert m.precision == resolve_precision("auto", "cpu", dreamer) and m.matmul_dtype == getattr(torch, m.precision)
    assert _pair()[0].set_precision("auto").precision == "float32"


@pytest.mark.parametrize("precision", ["float32", "bfloat16", "auto"])
def test_a_trained_model_loads_with_its_training_precision(tmp_path, precision):
    """train records the precision it used (config.json, checkpoint); load_model gives the model that one, so
    evaluate, rollout and monitor predict with the numerics the model was trained under."""
    import json

    from plants.reactor import campaign, sensors, simulate
    from worldmodel.config import DataConfig, RunConfig
    from worldmodel.data.loader import load
    from worldmodel.model.precision import resolve_precision
    from worldmodel.checkpoint import load_model
    from worldmodel.training.trainer import train

    data = tmp_path / "reactor"
    campaign.run_campaign(simulate.ReactorCampaign(steps=40, sensors=sensors.SensorConfig(n_wavelengths=64)), data,
                          runs=3, seed=2)
    cfg = RunConfig(ModelConfig(**{**SIZES, "deter": 256, "design": "dreamer"}), DataConfig(validation_fraction=0.34),
                    TrainConfig(steps=2, batch=2, seq=8, warmup=1, context=4, horizons=(1,), validate_every=2,
                                checkpoint_every=2, precision=precision))
    train(load([data], cfg.data, cfg.train.seq), tmp_path / "m", cfg, progress=False, log=lambda s: None)
    used = resolve_precision(precision, "cpu", cfg.model)
    assert json.loads((tmp_path / "m" / "config.json").read_text())["matmul_precision"] == used
    model, state = load_model(tmp_path / "m" / "checkpoint.pt")
    assert state["matmul_precision"] == used and model.precision == used
    assert model.matmul_dtype == getattr(torch, used)
    if precision == "float32":  # the stored precision wins over the configured one (auto resolves per machine)
        from worldmodel import checkpoint

        checkpoint.save(tmp_path / "other.pt", {**state, "matmul_precision": "bfloat16"})
        assert load_model(tmp_path / "other.pt")[0].precision == "bfloat16"
