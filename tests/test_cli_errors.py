"""Exit codes and messages as the README gives them: a usage error is one line and exit 2 before any work, bad data
or an output in the way is one line and exit 1, and nothing that was there before is touched."""

import math
import time

import pytest

from conftest import worldmodel
from plants.reactor import campaign, simulate, sensors
from worldmodel.config import DataConfig, ModelConfig, TrainConfig

TINY = ["--batch", 2, "--seq", 16, "--deter", 16, "--hidden", 16, "--stoch", 4, "--classes", 4, "--context", 4,
        "--quiet"]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """Six short reactor runs and a tiny model trained on them, its monitor calibration stored."""
    root = tmp_path_factory.mktemp("errors")
    campaign.run_campaign(simulate.ReactorCampaign(steps=100, sensors=sensors.SensorConfig(n_wavelengths=64)),
                          root / "data", runs=6, seed=3)
    res = worldmodel("train", root / "data", "--out", root / "model", "--steps", 4, *TINY)
    assert res.returncode == 0, res.stderr
    res = worldmodel("monitor", root / "model", root / "data" / "run-00000.mcap", "--out", root / "calibrated",
                     "--calibration-data", root / "data", "--quiet")
    assert res.returncode == 0, res.stderr
    return root


def _one_line(res, code: int, text: str) -> str:
    assert res.returncode == code, (res.returncode, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and text in lines[0], res.stderr
    assert "Traceback" not in res.stderr
    return lines[0]


@pytest.mark.parametrize("flag, value, expected", [
    ("--validation-fraction", "2", "between 0 and 1"),
    ("--validation-fraction", "-0.5", "between 0 and 1"),
    ("--validation-fraction", "0", "between 0 and 1"),  # was: one run held out, whatever the fraction said
    ("--validation-fraction", "1", "between 0 and 1"),
    ("--kl-dyn", "-1", ">= 0"),
    ("--kl-rep", "-0.1", ">= 0"),
    ("--free-nats", "nan", ">= 0"),
    ("--prior-recon", "inf", ">= 0"),
    ("--lr", "nan", "positive"),
    ("--lr", "0", "positive"),
    ("--checkpoint-minutes", "nan", "positive"),
    ("--steps", "0", "positive integer"),
    ("--decoder-basis", "-2", ">= 0"),
])
def test_impossible_training_flags_are_usage_errors_before_any_work(setup, tmp_path, flag, value, expected):
    start = time.monotonic()
    res = worldmodel("train", setup / "data", "--out", tmp_path / "run", "--steps", 2, *TINY, flag, value)
    line = _one_line(res, 2, expected)
    assert line.startswith(f"worldmodel train: error: argument {flag}: ")
    assert not (tmp_path / "run").exists() and time.monotonic() - start < 30


@pytest.mark.parametrize("make, field", [
    (lambda: ModelConfig(kl_dyn=-1.0), "kl_dyn"),
    (lambda: ModelConfig(kl_rep=math.inf), "kl_rep"),
    (lambda: ModelConfig(free_nats=math.nan), "free_nats"),
    (lambda: ModelConfig(prior_recon=-3.0), "prior_recon"),
    (lambda: ModelConfig(encoder_layers=-1), "encoder_layers"),
    (lambda: ModelConfig(transformer_heads=0), "transformer_heads"),
    (lambda: ModelConfig(deter=2.5), "deter"),
    (lambda: DataConfig(validation_fraction=0.0), "validation_fraction"),
    (lambda: DataConfig(validation_fraction=1.5), "validation_fraction"),
    (lambda: TrainConfig(lr=math.nan), "lr"),
    (lambda: TrainConfig(grad_clip=0.0), "grad_clip"),
    (lambda: TrainConfig(weight_decay=-1e-4), "weight_decay"),
    (lambda: TrainConfig(batch=0), "batch"),
    (lambda: TrainConfig(horizons=()), "horizons"),
    (lambda: TrainConfig(horizons=(5, 0)), "horizons"),
    (lambda: TrainConfig(checkpoint_minutes=math.nan), "checkpoint_minutes"),
])
def test_the_library_refuses_the_same_configurations(make, field):
    with pytest.raises(ValueError, match=f"^{field} must be"):
        make()
