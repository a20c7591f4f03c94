"""``worldmodel evaluate`` end to end on a tiny real reactor campaign and tiny checkpoints, through the console
script: the report's numbers against independent computations from the MCAP files, its plots, its determinism,
and one-line errors for input it cannot evaluate."""

import dataclasses
import json
import struct

import numpy as np
import pytest
import torch

from conftest import worldmodel
from plants.reactor import campaign, sensors, simulate
from plants.recording import read
from worldmodel import checkpoint
from worldmodel.cli import main
from worldmodel.config import DataConfig, ModelConfig, RunConfig, TrainConfig
from worldmodel.data.loader import load
from worldmodel.evaluation.openloop import horizon_nmse
from worldmodel.checkpoint import load_model
from worldmodel.training.trainer import train

C, H, K, STEPS = 12, 30, 8, 100
SENSOR_FIELDS = ["T_K", "Tj_K", "P_kPa", "coolant_flow_L_per_min", "coolant_inlet_K"]
TINY = ModelConfig(deter=32, hidden=32, embed=32, stoch=4, classes=4, encoder_units=32, decoder_units=32)


def _ok(res):
    assert res.returncode == 0, res.stderr
    return res


def _train(data, out, steps=20, validation_fraction=0.25, **model):
    """A tiny real training run (in-process: the console script's start-up would double this file's time)."""
    if model.get("stochastic", "categorical") != "categorical" or model.get("kind", "rssm") != "rssm":
        model.setdefault("design", "dreamer")  # the only design with these dynamics
    cfg = RunConfig(dataclasses.replace(TINY, **model), DataConfig(validation_fraction=validation_fraction),
                    TrainConfig(steps=steps, batch=8, seq=16, lr=1e-3, warmup=5, context=C, horizons=(1, 5),
                                validate_every=steps, checkpoint_every=steps))
    train(load([data], cfg.data, cfg.train.seq), out, cfg, progress=False, log=lambda s: None)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate")
    data = root / "reactor"
    cfg = simulate.ReactorCampaign(steps=STEPS, sensors=sensors.SensorConfig(n_wavelengths=64))
    campaign.run_campaign(cfg, data, runs=8, seed=11)
    env = {"WORLDMODEL_CACHE": str(root / "cache")}
    # two held-out runs of eight; a deterministic-GRU variant on the same split; a default split with one
    _train(data, root / "rssm")
    _train(data, root / "gru", stochastic="none")
    _train(data, root / "one", steps=2, validation_fraction=0.1)
    res = _ok(worldmodel("evaluate", root / "rssm", data, "--out", root / "report", "--context", C, "--horizon", H,
                         "--samples", K, "--compare", f"gru={root / 'gru' / 'checkpoint.pt'}", "--quiet", env=env))
    report = json.loads((root / "report" / "metrics.json").read_text())
    return root, data, env, res, report


def test_report_schema_and_configuration(setup):
    root, data, _, res, report = setup
    assert report["schema"] == "worldmodel-evaluation" and report["schema_version"] == 5
    assert report["config"] | {"arx": None} == {"context": C, "horizon": H, "samples": K, "seed": 0,
                                                "windows_per_run": 4, "lab_threshold": 0.1, "min_runs": 2,
                                                "observation_noise": True, "arx": None, "device": "cpu"}
    assert report["config"]["arx"] == {"p": 2, "q": 2, "ridge": 1e-4, "auto": False}
    d = report["data"]
    assert d["files"] == 8 and d["train_runs"] == 6 and len(d["heldout_runs"]) == 2 and d["plant"] == "cstr"
    assert d["training_split_matches_checkpoint"] is True
    assert d["channels"] == {"/cstr/sensors": [0, 5], "/cstr/spectrum": [5, 69]}
    assert d["dimensions"][:5] == [f"/cstr/sensors.{f}" for f in SENSOR_FIELDS]
    assert d["dimensions"][5] == "/cstr/spectrum.absorbance[0]" and len(d["dimensions"]) == 69
    # the held-out runs are the trainer's validation runs: the split of the checkpoint's data configuration
    split = load([data], DataConfig(validation_fraction=0.25), seq=16)
    assert d["heldout_runs"] == [ep.name for ep in split.val]
    starts = np.linspace(0, STEPS - C - H, 4).round().astype(int).tolist()
    assert d["windows"] == [{"run": r, "start": s} for r in d["heldout_runs"] for s in starts]
    assert [c["name"] for c in report["checkpoints"]] == ["rssm", "gru"]
    assert report["checkpoints"][1]["model"]["stochastic"] == "none" and report["checkpoints"][0]["step"] == 20
    assert set(report["versions"]) >= {"worldmodel", "torch", "numpy", "matplotlib", "python"}
    assert list(report["models"]) == ["persistence", "arx(2,2)", "rssm", "gru"]
    for name in report["models"]:
        assert name in res.stdout
    assert "lab h" in res.stdout and "metrics.json" in res.stdout


def _heldout_obs(report) -> dict:
    """Observations (T, 69) of each held-out run straight from its MCAP file, in the report's column order."""
    out = {}
    for path in report["data"]["heldout_runs"]:
        rec = read(path)
        sens = rec.channel("/cstr/sensors").data
        out[path] = np.concatenate([np.stack([sens[f] for f in SENSOR_FIELDS], 1),
                                    rec.channel("/cstr/spectrum").data["absorbance"]], 1).astype(np.float64)
    return out


def test_persistence_nmse_recomputed_from_the_recordings(setup):
    root, _, _, _, report = setup
    std = np.array(checkpoint.load(root / "rssm" / "checkpoint.pt")["normalisation"]["obs_std"], np.float64)
    obs = _heldout_obs(report)
    per_run = {}
    for w in report["data"]["windows"]:
        y = obs[w["run"]]
        s = w["start"]
        err = ((y[s + C:s + C + H] - y[s + C - 1]) / std) ** 2  # (H, O): the last context step, repeated
        per_run.setdefault(w["run"], []).append(err.mean(1))
    runs = np.array([np.mean(v, 0) for v in per_run.values()])  # (R, H)
    p = report["models"]["persistence"]
    np.testing.assert_allclose(p["nmse_dims"]["per_run"], runs, rtol=1e-4)
    np.testing.assert_allclose(p["nmse_dims"]["mean"], runs.mean(0), rtol=1e-4)
    np.testing.assert_allclose(p["nmse_dims"]["std"], runs.std(0, ddof=1), rtol=1e-3)
    assert p["samples"] is None


def test_readings_recomputed_from_the_recordings(setup):
    """Each sensor field is a reading, the spectrum one more, scored on principal components of the training runs;
    the headline is their plain mean."""
    root, data, _, _, report = setup
    norm = checkpoint.load(root / "rssm" / "checkpoint.pt")["normalisation"]
    mean, std = np.array(norm["obs_mean"], np.float64), np.array(norm["obs_std"], np.float64)
    assert list(report["data"]["readings"]) == [f"/cstr/sensors.{f}" for f in SENSOR_FIELDS] + \
        ["/cstr/spectrum.absorbance"]
    # the spectrum's basis, independently: the fewest eigenvectors of its normalised covariance explaining 99 %
    split = load([data], DataConfig(validation_fraction=0.25), seq=16)
    x = (np.concatenate([ep.obs[:, 5:] for ep in split.train]).astype(np.float64) - mean[5:]) / std[5:]
    w, v = np.linalg.eigh(np.cov(x.T))
    w, v = w[::-1], v[:, ::-1]
    k = int(np.argmax(np.cumsum(w) / w.sum() >= 0.99)) + 1
    spec = report["data"]["readings"]["/cstr/spectrum.absorbance"]
    assert spec["components"] == k and 1 <= k < 64 and spec["explained"] == pytest.approx(w[:k].sum() / w.sum())
    obs = _heldout_obs(report)
    per_run: dict = {}
    for win in report["data"]["windows"]:
        y, s = obs[win["run"]], win["start"]
        d = (y[s + C:s + C + H] - y[s + C - 1]) / std  # (H, O) persistence's normalised error
        pcs = (d[:, 5:] @ v[:, :k]) ** 2  # (H, k): the signs of the eigenvectors do not matter
        per_run.setdefault(win["run"], []).append(np.column_stack([d[:, :5] ** 2, pcs.sum(1) / w[:k].sum()]))
    runs = np.array([np.mean(r, 0) for r in per_run.values()])  # (R, H, 6)
    p = report["models"]["persistence"]
    for j, name in enumerate(report["data"]["readings"]):
        # float32 observations of ~300 K, errors of ~0.1 K: rounding of a few 1e-4
        np.testing.assert_allclose(p["readings"][name]["nmse"]["mean"], runs[:, :, j].mean(0), rtol=2e-3)
    np.testing.assert_allclose(p["nmse"]["per_run"], runs.mean(-1), rtol=2e-3)
    np.testing.assert_allclose(p["nmse"]["mean"], runs.mean((0, 2)), rtol=2e-3)
    lab = int(np.argmax(runs.mean((0, 2)) > 0.1)) + 1 if (runs.mean((0, 2)) > 0.1).any() else None
    assert p["lab_horizon"] == lab
    # the spectrum's per-wavelength figure beside it
    dims = np.array(p["dimensions"]["nmse_mean"])
    np.testing.assert_allclose(p["readings"]["/cstr/spectrum.absorbance"]["nmse_columns"], dims[:, 5:].mean(1),
                               rtol=1e-6)


def test_world_model_scores_are_consistent(setup):
    root, data, _, _, report = setup
    model, state = load_model(root / "rssm" / "checkpoint.pt")
    split = load([data], DataConfig(validation_fraction=0.25), seq=16)
    # the mode rollout scored as training's validation with samples=1 scores it
    expected = horizon_nmse(model, split.val, C, [1, 10, H], model.obs_std.numpy())
    m = report["models"]["rssm"]
    for h, v in expected.items():
        assert m["nmse_mode"]["mean"][h - 1] == pytest.approx(v, rel=1e-4)
    # the point prediction is the mean of the samples: its error is the samples' nmse_of_mean
    assert m["point"] == "mean of samples"
    np.testing.assert_allclose(m["nmse"]["mean"], m["samples"]["nmse_of_mean"]["mean"], rtol=1e-6)
    assert len(m["nmse"]["mean"]) == H and len(m["dimensions"]["nmse_mean"]) == H
    dims = np.array(m["dimensions"]["nmse_mean"])  # (H, O): the dimensions' curve is their mean
    np.testing.assert_allclose(dims.mean(1), m["nmse_dims"]["mean"], rtol=1e-6)
    by_reading = np.array([r["nmse"]["mean"] for r in m["readings"].values()])  # (6, H)
    np.testing.assert_allclose(by_reading.mean(0), m["nmse"]["mean"], rtol=1e-6)
    for name, r in m["readings"].items():
        cov = m["samples"]["readings"][name]
        assert all(0 <= a <= b <= 1 for a, b in zip(cov["coverage_50"], cov["coverage_90"])), name
    np.testing.assert_allclose(np.array(m["channels"]["/cstr/sensors"]["nmse"]["mean"]), dims[:, :5].mean(1),
                               rtol=1e-6)
    for name in ("rssm", "gru", "arx(2,2)"):
        s = report["models"][name]["samples"]
        for key in ("coverage_50", "coverage_90"):
            assert all(0 <= v <= 1 for v in s[key]["mean"])
        assert s["overall"]["coverage_90"] >= s["overall"]["coverage_50"]
        assert all(v > 0 for v in s["crps"]["mean"])
        assert set(s["channels"]) == {"/cstr/sensors", "/cstr/spectrum"}
    # a deterministic state (--stochastic none) gives K equal latent samples; the categorical RSSM and ARX spread
    assert max(report["models"]["gru"]["samples"]["latent_sharpness"]["mean"]) < 1e-4  # float rounding only
    # (the anchored design's first forecast is its filtered state's, before any prior sample: it spreads only as
    # much as the samples' posteriors differ; from the second step on its prior samples' innovations spread it)
    rssm_spread = report["models"]["rssm"]["samples"]["latent_sharpness"]["mean"]
    assert rssm_spread[0] > 1e-4 and min(rssm_spread[1:]) > 1e-3
    # the samples scored carry each reading's one-step error on the context as noise: the GRU's spread is that
    # noise alone (a K-sample standard deviation falls short of sigma by a few %), the RSSM's at least as much
    for name in ("gru", "rssm"):
        s = report["models"][name]["samples"]
        noise = np.array(s["observation_noise"])
        assert noise.shape == (len(report["data"]["dimensions"]),) and (noise > 0).all()
        assert min(s["sharpness"]["mean"]) > 0.75 * float(np.mean(noise))
    gru = report["models"]["gru"]["samples"]
    assert max(gru["sharpness"]["mean"]) < 1.05 * float(np.mean(gru["observation_noise"]))
    assert min(report["models"]["arx(2,2)"]["samples"]["sharpness"]["mean"]) > 1e-3
    assert report["models"]["arx(2,2)"]["rows"] == 6 * (STEPS - 2)


def test_plots_are_valid_pngs(setup):
    root = setup[0]
    for name in ("nmse_vs_horizon.png", "traces.png"):
        raw = (root / "report" / name).read_bytes()
        assert raw[:8] == b"\x89PNG\r\n\x1a\n" and raw[12:16] == b"IHDR"
        width, height = struct.unpack(">II", raw[16:24])
        assert width > 400 and height > 200
        import matplotlib.image

        assert matplotlib.image.imread(root / "report" / name).shape[:2] == (height, width)
    assert not list((root / "report").glob("*.tmp-*"))


def test_same_seed_same_report_other_seed_other_samples(setup, monkeypatch, capsys):
    root, data, env, _, report = setup
    monkeypatch.setenv("WORLDMODEL_CACHE", env["WORLDMODEL_CACHE"])
    args = ["evaluate", str(root / "rssm"), str(data), "--context", str(C), "--horizon", str(H), "--samples", str(K),
            "--compare", f"gru={root / 'gru' / 'checkpoint.pt'}", "--quiet", "--plot-runs", "0"]
    # in-process (cli.main, whatever torch's RNG state is here) gives the console script's bytes
    assert main(args + ["--out", str(root / "again")]) == 0
    assert (root / "again" / "metrics.json").read_text() == (root / "report" / "metrics.json").read_text()
    assert main(args + ["--out", str(root / "seed1"), "--seed", "1"]) == 0
    other = json.loads((root / "seed1" / "metrics.json").read_text())
    for name in ("rssm", "arx(2,2)"):
        assert other["models"][name]["samples"]["crps"] != report["models"][name]["samples"]["crps"]
    # point predictions that do not sample stay: ARX's, the world model's mode rollout; its sample mean moves
    assert other["models"]["arx(2,2)"]["nmse"] == report["models"]["arx(2,2)"]["nmse"]
    assert other["models"]["rssm"]["nmse_mode"] == report["models"]["rssm"]["nmse_mode"]
    assert other["models"]["rssm"]["nmse"] != report["models"]["rssm"]["nmse"]
    capsys.readouterr()
    assert main(args + ["--out", str(root / "again")]) == 1  # an existing report is kept
    assert "exists" in capsys.readouterr().err


@pytest.fixture(scope="module")
def pendulum(setup):
    out = setup[0] / "pendulum"
    assert main(["simulate", "gym:Pendulum-v1", "--runs", "4", "--steps", "60", "--out", str(out), "--quiet"]) == 0
    return out


@pytest.mark.parametrize("case, message, code", [
    ("other plant", "trained on other data", 1),
    ("horizon", "longer than every held-out run", 1),
    ("one held-out run", "only 1 held-out run", 1),
    ("other split", "trained on other runs", 1),
    ("corrupt checkpoint", "not a readable checkpoint", 1),
    ("no columns", "its configuration is not readable by this version", 1),
    pytest.param("cuda", "--device cuda asked for, but torch sees no CUDA device", 2,
                 marks=pytest.mark.skipif(torch.cuda.is_available(), reason="a machine without CUDA")),
    ("not mcap", "not an MCAP file", 1),
    ("samples 0", "expected a positive integer", 2),
])
def test_bad_input_is_one_line_and_nonzero(setup, pendulum, case, message, code):
    root, data, env, _, _ = setup
    out = root / f"bad-{case.replace(' ', '-')}"
    ckpt = root / "rssm"
    args = ["--horizon", 20]
    if case == "other plant":
        data = pendulum
    elif case == "horizon":
        args = ["--horizon", STEPS]
    elif case == "one held-out run":
        ckpt = root / "one"
    elif case == "other split":
        args += ["--compare", root / "one"]
    elif case == "corrupt checkpoint":
        ckpt = root / "corrupt.pt"
        ckpt.write_bytes((root / "rssm" / "checkpoint.pt").read_bytes()[:3000])
    elif case == "no columns":  # a data description without its columns
        state = checkpoint.load(root / "rssm" / "checkpoint.pt")
        del state["data"]["columns"]
        ckpt = root / "no-columns.pt"
        checkpoint.save(ckpt, state)
    elif case == "cuda":
        args += ["--device", "cuda"]
    elif case == "not mcap":
        data = root / "notes.mcap"
        data.write_text("not a recording\n")
    elif case == "samples 0":
        args += ["--samples", 0]
    res = worldmodel("evaluate", ckpt, data, "--out", out, "--quiet", *args, env=env)
    assert res.returncode == code, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], res.stderr
    assert "Traceback" not in res.stderr
    assert not (out / "metrics.json").exists()
