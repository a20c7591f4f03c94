"""Training on MCAP logs: the loss falls, resume is exact, checkpoints are atomic and checked, bad input is one line."""

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import default_sigint, worldmodel
from plants.reactor import campaign, simulate, sensors
from worldmodel import checkpoint
from worldmodel.data import loader as D
from worldmodel.training import trainer as T
from worldmodel.config import DataConfig, ModelConfig, RunConfig, TrainConfig
from worldmodel.errors import CheckpointError, DataError, TrainError

TINY = ModelConfig(deter=32, hidden=32, embed=32, stoch=4, classes=4, encoder_units=32, decoder_units=32)


def _cfg(**train):
    return RunConfig(TINY, DataConfig(), TrainConfig(**{"steps": 30, "batch": 4, "seq": 24, "validate_every": 15,
                                                        "checkpoint_every": 15, "warmup": 5, "lr": 1e-3,
                                                        "context": 8, "horizons": (1, 5), **train}))


@pytest.fixture(scope="module")
def reactor_runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("reactor")
    cfg = simulate.ReactorCampaign(steps=100, sensors=sensors.SensorConfig(n_wavelengths=64))
    campaign.run_campaign(cfg, out, runs=6, seed=3)
    return out


def _state(path):
    return checkpoint.load(path)["model"]


def test_data_split_by_run_and_normalised_on_training_runs(reactor_runs):
    ds = D.load([reactor_runs], DataConfig(validation_fraction=0.3), seq=24)
    assert ds.obs_topics == ("/cstr/sensors", "/cstr/spectrum") and ds.action_topics == ("/cstr/action",)
    assert ds.spec.obs_groups == (("cstr_sensors", 5), ("cstr_spectrum", 64))
    assert len(ds.val) == 2 and len(ds.train) == 4
    assert not {e.name for e in ds.val} & {e.name for e in ds.train}
    train_obs = np.concatenate([e.obs for e in ds.train])
    np.testing.assert_allclose(ds.obs_mean, train_obs.mean(0), rtol=1e-5)
    sampler = D.SequenceSampler(ds.train, 24, 5, seed=0)
    batch = sampler.sample()
    assert batch["obs"].shape == (5, 24, 69) and batch["is_first"][:, 0].all() and not batch["is_first"][:, 1:].any()


@pytest.mark.parametrize("design", ["anchored", "dreamer"])
def test_training_lowers_the_loss_and_logs(reactor_runs, tmp_path, design):
    ds = D.load([reactor_runs], DataConfig(), seq=24)
    cfg = _cfg(steps=60, validate_every=30)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, design=design))
    result = T.train(ds, tmp_path / "run", cfg, progress=False, log=lambda s: None)
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in lines if "loss" in r]
    if design == "dreamer":
        assert np.mean(losses[-3:]) < 0.7 * losses[0]
    else:  # scale-free (measured against its running typical errors): test_anchored_model_fits_a_batch
        assert np.isfinite(losses).all() and all(k in lines[-2] for k in ("mse/recon", "mse/open", "branch_start"))
    vals = [r for r in lines if r.get("validation")]
    assert [v["step"] for v in vals] == [30, 60] and "nmse_h5" in result
    assert 0 <= result["data_wait_fraction"] < 0.5
    saved = checkpoint.load(tmp_path / "run" / "checkpoint.pt")
    assert saved["step"] == 60 and saved["config"]["model"]["stoch"] == 4
    assert saved["normalisation"]["obs_mean"] == pytest.approx(ds.obs_mean.tolist(), rel=1e-6)


def test_anchored_model_fits_a_batch(reactor_runs):
    """The anchored loss trains: on one batch, repeated steps bring the posterior's reconstruction and the
    open-loop forecasts (its plain mean squared errors) well below those of the linear skip it starts as."""
    from worldmodel.model.loss import world_model_loss

    ds = D.load([reactor_runs], DataConfig(), seq=24)
    cfg = _cfg()
    model = T.build_model(cfg, ds, "cpu")
    opt = T.make_optimizer(model, 3e-3)
    batch = {k: torch.as_tensor(v) for k, v in D.SequenceSampler(ds.train, 24, 8, 0).sample().items()}
    first = None
    for _ in range(150):
        loss, m = world_model_loss(model, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = first or m
    assert m["mse/recon"] < 0.5 * first["mse/recon"] and m["mse/open"] < first["mse/open"]


def test_learning_rate_schedules():
    constant = TrainConfig(steps=1000, warmup=100)
    cosine = TrainConfig(steps=1000, warmup=100, lr_schedule="cosine", lr_final_fraction=0.1)
    for cfg in (constant, cosine):
        assert T.lr_factor(0, cfg) == pytest.approx(0.01) and T.lr_factor(49, cfg) == pytest.approx(0.5)
    assert [T.lr_factor(s, constant) for s in (99, 500, 999)] == [1.0, 1.0, 1.0]
    falling = [T.lr_factor(s, cosine) for s in range(99, 1000)]
    assert falling[0] == pytest.approx(1.0, abs=1e-4) and falling[-1] == pytest.approx(0.1)
    assert all(a >= b for a, b in zip(falling, falling[1:]))
    assert T.lr_factor(549, cosine) == pytest.approx(0.55, abs=1e-2)  # half-way down the cosine
    with pytest.raises(ValueError, match="lr_schedule"):
        TrainConfig(lr_schedule="step")


def test_resume_ends_where_an_uninterrupted_run_would(reactor_runs, tmp_path):
    ds = D.load([reactor_runs], DataConfig(), seq=24)
    cfg = _cfg(lr_schedule="cosine")  # the schedule resumes at the saved step
    T.train(ds, tmp_path / "whole", cfg, progress=False, log=lambda s: None)
    T.train(ds, tmp_path / "split", cfg, progress=False, log=lambda s: None, stop_after=12)
    assert checkpoint.load(tmp_path / "split" / "checkpoint.pt")["step"] == 12
    T.train(ds, tmp_path / "split", cfg, resume=True, progress=False, log=lambda s: None)
    whole, split = _state(tmp_path / "whole" / "checkpoint.pt"), _state(tmp_path / "split" / "checkpoint.pt")
    for k in whole:
        torch.testing.assert_close(whole[k], split[k], rtol=0, atol=0, msg=k)


def test_resume_after_kill_logs_each_step_once(reactor_runs, tmp_path):
    """After kill -9 the log holds lines past the last checkpoint (and maybe one cut short); the resumed run logs
    those steps again, so they are dropped first: the log reads as an uninterrupted run's."""
    ds = D.load([reactor_runs], DataConfig(), seq=24)
    cfg = _cfg()
    T.train(ds, tmp_path / "whole", cfg, progress=False, log=lambda s: None)
    T.train(ds, tmp_path / "split", cfg, progress=False, log=lambda s: None, stop_after=12)
    log = tmp_path / "split" / "metrics.jsonl"
    whole = [json.loads(x) for x in (tmp_path / "whole" / "metrics.jsonl").read_text().splitlines()]
    later = [json.dumps(r) + "\n" for r in whole if r["step"] > 12][:2]
    assert later, "the uninterrupted run logs steps after 12"
    with open(log, "a") as f:  # what a run killed after its checkpoint at 12 leaves behind
        f.write("".join(later) + '{"step": 2')
    T.train(ds, tmp_path / "split", cfg, resume=True, progress=False, log=lambda s: None)
    split = [json.loads(x) for x in log.read_text().splitlines()]
    assert [r["step"] for r in split] == [r["step"] for r in whole]


def test_resume_refuses_a_changed_config_and_other_data(reactor_runs, tmp_path):
    ds = D.load([reactor_runs], DataConfig(), seq=24)
    T.train(ds, tmp_path / "r", _cfg(), progress=False, log=lambda s: None, stop_after=3)
    with pytest.raises(TrainError, match="changed configuration.*lr"):
        T.train(ds, tmp_path / "r", _cfg(lr=5e-4), resume=True, progress=False)
    with pytest.raises(TrainError, match="exists: pass --resume"):
        T.train(ds, tmp_path / "r", _cfg(), progress=False)
    other = D.load([reactor_runs], DataConfig(obs=("/cstr/sensors",)), seq=24)
    with pytest.raises(TrainError, match="channels differ"):
        T.train(other, tmp_path / "r", _cfg(), resume=True, progress=False)
    path = tmp_path / "r" / checkpoint.FILENAME  # a configuration with a field this version does not have
    state = checkpoint.load(path)
    state["config"]["train"]["momentum"] = 0.9
    checkpoint.save(path, state)
    with pytest.raises(CheckpointError, match=re.escape(f"{path}: its configuration is not readable by this version")):
        T.train(ds, tmp_path / "r", _cfg(), resume=True, progress=False)
    res = worldmodel("train", reactor_runs, "--out", tmp_path / "r", "--resume", "--quiet")
    assert res.returncode == 1 and res.stderr.splitlines() == [
        f"worldmodel: error: {path}: its configuration is not readable by this version"], res.stderr


@pytest.mark.skipif(torch.cuda.is_available(), reason="a machine without CUDA")
def test_cuda_asked_for_where_there_is_none(reactor_runs, tmp_path):
    ds = D.load([reactor_runs], DataConfig(), seq=24)
    with pytest.raises(TrainError, match="--device cuda asked for, but torch sees no CUDA device"):
        T.train(ds, tmp_path, _cfg(device="cuda"), progress=False)
    assert not (tmp_path / "config.json").exists()


def test_corrupt_and_foreign_checkpoints(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(os.urandom(2000))
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        checkpoint.load(bad)
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a worldmodel checkpoint"):
        checkpoint.load(tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        checkpoint.load(tmp_path / "absent.pt")


def test_bad_data(reactor_runs, tmp_path):
    with pytest.raises(DataError, match="no run is at least 500 steps"):
        D.load([reactor_runs], DataConfig(), seq=500)
    with pytest.raises(DataError, match="holds no .mcap"):
        D.load([tmp_path], DataConfig(), seq=10)
    with pytest.raises(DataError, match="no channel /nope; it has /cstr/action"):
        D.load([reactor_runs], DataConfig(obs=("/nope",)), seq=10)
    one = tmp_path / "one"
    one.mkdir()
    (one / "run-00000.mcap").write_bytes((reactor_runs / "run-00000.mcap").read_bytes())
    with pytest.raises(DataError, match="at least 2 runs"):
        D.load([one], DataConfig(), seq=10)


def test_cli_train_and_its_errors(reactor_runs, tmp_path):
    out = tmp_path / "cli"
    args = ["train", reactor_runs, "--out", out, "--steps", 6, "--batch", 2, "--seq", 16, "--deter", 16,
            "--hidden", 16, "--stoch", 4, "--classes", 4, "--validate-every", 3, "--context", 4,
            "--design", "dreamer", "--recon-weighting", "groups", "--lr-schedule", "cosine", "--quiet"]
    res = worldmodel(*args)
    assert res.returncode == 0, res.stderr
    assert "validation open-loop normalised MSE" in res.stdout and (out / "checkpoint.pt").exists()
    saved_cfg = json.loads((out / "config.json").read_text())["config"]
    assert saved_cfg["model"]["recon_weighting"] == "groups" and saved_cfg["train"]["lr_schedule"] == "cosine"
    res = worldmodel(*args[:-1], "--lr", "0.01", "--resume", "--quiet")
    assert res.returncode == 1 and "changed configuration" in res.stderr and len(res.stderr.splitlines()) == 1
    res = worldmodel("train", reactor_runs, "--out", out, "--resume", "--steps", 8, "--quiet")
    assert res.returncode == 1 or res.returncode == 0
    # a flag of the other design is one usage line, before any work
    for other, design in (("--recon-weighting", "dreamer"), ("--open-loop", "anchored"), ("--skip-fit", "anchored")):
        value = {"--recon-weighting": "groups", "--open-loop": "2", "--skip-fit": "least_squares"}[other]
        chosen = ["--design", "dreamer"] if design == "anchored" else []
        res = worldmodel("train", reactor_runs, "--out", tmp_path / "o", other, value, *chosen, "--quiet")
        assert res.returncode == 2 and f"applies to --design {design} only" in res.stderr, res.stderr
    # --skip-fit reaches the anchored configuration (the default is the Huber fit)
    from worldmodel.cli import build_parser
    from worldmodel.cli.train import _config
    parsed = build_parser().parse_args(["train", str(reactor_runs), "--out", str(tmp_path / "s"), "--skip-fit",
                                        "least_squares"])
    assert _config(parsed, RunConfig()).model.anchor_skip_fit == "least_squares"
    assert RunConfig().model.anchor_skip_fit == "huber"
    bad = tmp_path / "junk.pt"
    bad.write_bytes(b"junk")
    for cmd, message in ((["train", tmp_path / "nothing", "--out", tmp_path / "x"], "no such file"),
                         (["train", reactor_runs, "--out", tmp_path / "y", "--seq", 1000], "no run is at least"),
                         (["train", reactor_runs, "--out", tmp_path / "z", "--steps", 0], "--steps")):
        res = worldmodel(*cmd, "--quiet")
        assert res.returncode in (1, 2) and message in res.stderr and "Traceback" not in res.stderr, res.stderr


def test_ctrl_c_writes_a_checkpoint(reactor_runs, tmp_path):
    exe = Path(sys.executable).parent / "worldmodel"
    out = tmp_path / "int"
    proc = subprocess.Popen([str(exe), "train", str(reactor_runs), "--out", str(out), "--steps", "100000",
                             "--batch", "2", "--seq", "16", "--deter", "16", "--hidden", "16", "--stoch", "4",
                             "--classes", "4", "--quiet"], start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint)
    deadline = time.time() + 120
    while not (out / "metrics.jsonl").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    saved = checkpoint.load(out / "checkpoint.pt")
    assert saved["step"] > 0 and "Traceback" not in err


def _same(a, b, where="checkpoint") -> None:
    """a == b, tensors by torch.equal (bit for bit), through dicts and lists."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape, where
        same = torch.equal(a, b)
        assert same, f"{where} differs by up to {(a.double() - b.double()).abs().max().item():.3g}"
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            _same(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{where}[{i}]")
    else:
        assert a == b, (where, a, b)


def test_ctrl_c_in_a_step_then_resume_ends_where_an_uninterrupted_run_would(reactor_runs, tmp_path):
    """SIGINT right after a step's batch is drawn (sent by the trainer to itself, WORLDMODEL_TEST_SIGINT_AT_STEP,
    handled by its real signal handler): the checkpoint is that of the whole step, and --resume ends bit for bit
    where an uninterrupted run does: weights, optimiser, schedule, sampler and RNG state."""
    exe = Path(sys.executable).parent / "worldmodel"
    cmd = [str(exe) if exe.exists() else sys.executable, *([] if exe.exists() else ["-m", "worldmodel.cli"]),
           "train", str(reactor_runs), "--steps", "24", "--batch", "2", "--seq", "16", "--deter", "16", "--hidden",
           "16", "--stoch", "4", "--classes", "4", "--context", "4", "--warmup", "4", "--lr-schedule", "cosine",
           "--quiet"]

    def run(out, *more, env=None):
        return subprocess.run(cmd + ["--out", str(out), *more], capture_output=True, text=True, timeout=300,
                              env={**os.environ, **(env or {})}, preexec_fn=default_sigint)

    assert run(tmp_path / "whole").returncode == 0
    cut = run(tmp_path / "split", env={T.SIGINT_AT_STEP: "9"})
    assert cut.returncode == 130 and "Traceback" not in cut.stderr, cut.stderr
    saved = checkpoint.load(tmp_path / "split" / "checkpoint.pt")
    assert saved["step"] == 9 and saved["scheduler"]["last_epoch"] == 9
    logged = [json.loads(x)["step"] for x in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    assert logged == [1], logged
    res = run(tmp_path / "split", "--resume")
    assert res.returncode == 0, res.stderr
    whole, split = checkpoint.load(tmp_path / "whole" / "checkpoint.pt"), checkpoint.load(tmp_path / "split" /
                                                                                        "checkpoint.pt")
    for key in ("step", "model", "optimizer", "scheduler", "sampler", "torch_rng"):
        _same(whole[key], split[key], key)
    metrics = [json.loads(x) for x in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in metrics if not r.get("validation")] == [1, 10, 20]


def test_bench_json_has_the_standard_figures():
    res = worldmodel("bench", "--json", "--repeats", "1")
    assert res.returncode == 0, res.stderr
    figures = json.loads(res.stdout)
    assert figures["train_step_ms"] > 0 and figures["imagine_s"] > 0 and figures["parameters"] > 1_000_000
