"""Exit codes and messages as the README gives them: a usage error is one line and exit 2 before any work, bad data
or an output in the way is one line and exit 1, and nothing that was there before is touched."""

import json
import math
import os
import time

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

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
                     "--calibration-data", root / "data", "--false-alarm-rate", "0.01", "--quiet")
    assert res.returncode == 0, res.stderr
    return root


def _one_line(res, code: int, text: str) -> str:
    assert res.returncode == code, (res.returncode, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and text in lines[0], res.stderr
    assert "Traceback" not in res.stderr
    return lines[0]


def _tree(folder) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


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


def test_monitor_exits_1_on_a_file_of_which_nothing_decodes(setup, tmp_path):
    """Written with the plain mcap library: the reactor's channels and schemas, but not one message decodes."""
    junk = tmp_path / "junk.mcap"
    with open(setup / "data" / "run-00001.mcap", "rb") as f, open(junk, "wb") as g:
        reader, writer = make_reader(f), Writer(g)
        writer.start()
        summary = reader.get_summary()
        schemas = {i: writer.register_schema(s.name, s.encoding, s.data) for i, s in summary.schemas.items()}
        channels = {i: writer.register_channel(c.topic, c.message_encoding, schemas.get(c.schema_id, 0), c.metadata)
                    for i, c in summary.channels.items()}
        for m in reader.iter_metadata():
            writer.add_metadata(m.name, m.metadata)
        for _, channel, message in reader.iter_messages():
            writer.add_message(channels[channel.id], message.log_time, b"\xff" * 3, message.publish_time)
        writer.finish()
    res = worldmodel("monitor", setup / "model", junk, "--out", tmp_path / "mon", "--quiet")
    _one_line(res, 1, "does not decode")  # refused as a whole file (a damaged one too), before any step
    assert str(junk) in res.stderr


def test_monitor_refuses_to_replace_an_earlier_monitoring_unless_overwrite(setup, tmp_path):
    out, run = tmp_path / "mon", setup / "data" / "run-00002.mcap"
    assert worldmodel("monitor", setup / "model", run, "--out", out, "--quiet").returncode == 0
    before = _tree(out)
    assert sorted(before) == ["alarms.json", "monitor.rrd", "run-00002.scores.csv"]
    res = worldmodel("monitor", setup / "model", run, "--out", out, "--quiet")
    _one_line(res, 1, f"{out / 'alarms.json'} exists (and 2 more): pass --overwrite")
    assert _tree(out) == before
    (out / "alarms.json").write_text("{}")
    res = worldmodel("monitor", setup / "model", run, "--out", out, "--overwrite", "--quiet")
    assert res.returncode == 0, res.stderr
    assert [r["name"] for r in json.loads((out / "alarms.json").read_text())["runs"]] == ["run-00002"]


def test_a_validation_fraction_that_holds_out_every_run_is_one_line(setup, tmp_path):
    runs = len(list((setup / "data").glob("*.mcap")))
    res = worldmodel("train", setup / "data", "--out", tmp_path / "run", "--validation-fraction", 0.95, *TINY)
    _one_line(res, 1, f"--validation-fraction 0.95 holds out all {runs} runs")


def test_train_refuses_a_folder_with_the_metrics_of_a_run_that_never_checkpointed(setup, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.jsonl").write_text('{"step": 1, "loss": 3.0}\n')
    res = worldmodel("train", setup / "data", "--out", out, "--steps", 2, *TINY)
    _one_line(res, 1, f"{out / 'metrics.jsonl'} exists but {out / 'checkpoint.pt'} does not")
    assert _tree(out) == {"metrics.jsonl": b'{"step": 1, "loss": 3.0}\n'}


@pytest.mark.parametrize("command", ["train", "evaluate", "monitor", "rollout", "whatif", "monitor --rrd", "demo"])
def test_an_output_path_in_the_way_fails_before_any_work(setup, tmp_path, command):
    """A file where a folder is needed (or a folder where a file is): one line, exit 1, at once, nothing touched."""
    blocker = tmp_path / "a-file"
    blocker.write_text("keep me")
    ckpt, data = setup / "model", setup / "data"
    args = {"train": ["train", data, "--out", blocker, "--steps", 2, *TINY],
            "evaluate": ["evaluate", ckpt, data, "--out", blocker],
            "monitor": ["monitor", ckpt, data, "--out", blocker / "sub"],
            "rollout": ["rollout", ckpt, data, "--out", blocker / "r.rrd"],
            "whatif": ["whatif", ckpt, data / "run-00001.mcap", "--at", 5, "--out", blocker / "w.rrd"],
            "monitor --rrd": ["monitor", ckpt, data, "--out", tmp_path / "mon", "--rrd", blocker / "m.rrd"],
            "demo": ["demo", "--out", tmp_path / "d", "--model-out", tmp_path / "m", "--rrd", blocker / "d.rrd"],
            }[command]
    start = time.monotonic()
    res = worldmodel(*args)
    _one_line(res, 1, str(blocker))
    assert "not a folder" in res.stderr
    assert time.monotonic() - start < 30
    assert blocker.read_text() == "keep me" and sorted(os.listdir(tmp_path)) == ["a-file"]
    folder = tmp_path / "x.rrd"
    folder.mkdir()
    if command in ("rollout", "whatif"):
        res = worldmodel(*args[:-1], folder, "--overwrite")
        _one_line(res, 1, f"--out {folder} is a folder")
