"""The workbench loop (worldmodel explore): decisions follow the recorded uncertainty, real runs are real MCAP
recordings of the planned experiments, the accepted error is what the recordings say, and it is deterministic."""

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import worldmodel
from plants.reactor import campaign, sensors, simulate
from plants.recording import read
from worldmodel.training import trainer as T
from worldmodel import checkpoint, workbench as W
from worldmodel.config import DataConfig, ModelConfig, RunConfig, TrainConfig
from worldmodel.data.loader import load

TINY = ModelConfig(deter=32, hidden=32, embed=32, stoch=4, classes=4, encoder_units=32, decoder_units=32)
SMALL = ["--candidates", 5, "--horizon", 12, "--context", 8, "--samples", 4, "--policy", "open-loop", "--quiet"]


def _train(data_dir, out, seed=0, obs=()):
    cfg = RunConfig(TINY, DataConfig(obs=obs), TrainConfig(steps=30, batch=4, seq=24, validate_every=30, warmup=5,
                                                           lr=1e-3, context=8, horizons=(1, 5), seed=seed))
    T.train(load([data_dir], cfg.data, 24), out, cfg, progress=False, log=lambda s: None)
    return out / "checkpoint.pt"


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("workbench")
    cfg = simulate.ReactorCampaign(steps=80, sensors=sensors.SensorConfig(n_wavelengths=64))
    campaign.run_campaign(cfg, root / "data", runs=6, seed=3)
    return {"root": root, "data": root / "data", "ckpt": _train(root / "data", root / "model")}


def _explore(setup, out, *args):
    res = worldmodel("explore", setup["ckpt"], "--out", out, *SMALL, *args)
    assert res.returncode == 0, res.stderr
    return json.loads((out / "report.json").read_text()), np.load(out / "outcomes.npz")


@pytest.fixture(scope="module")
def extremes(setup):
    """The same five candidates explored with threshold 0 (all real) and inf (none real)."""
    root = setup["root"]
    return _explore(setup, root / "t0", "--threshold", 0), _explore(setup, root / "tinf", "--threshold", "inf")


def _files(folder: Path) -> set[str]:
    return {p.name for p in folder.glob("*.mcap")} if folder.exists() else set()


def test_threshold_zero_runs_everything_real_and_inf_nothing(setup, extremes):
    (r0, a0), (rinf, ainf) = extremes
    root = setup["root"]
    assert r0["real_runs"] == r0["real_runs_total"] == 5 and r0["saved_runs"] == 0 and r0["accepted"] == 0
    assert _files(root / "t0" / "real") == {f"run-{i:05d}.mcap" for i in range(1, 6)}
    assert not _files(root / "t0" / "scoring") and not _files(root / "t0" / "calibration")
    assert rinf["real_runs"] == 0 and rinf["saved_runs"] == 5 and rinf["threshold"] == "inf"
    assert not _files(root / "tinf" / "real") and len(_files(root / "tinf" / "scoring")) == 5
    # every candidate's figures depend on (seed, index) only, not on what else was run for real
    assert [c["uncertainty"] for c in r0["candidates"]] == [c["uncertainty"] for c in rinf["candidates"]]
    assert [c["nmse"] for c in r0["candidates"]] == [c["nmse"] for c in rinf["candidates"]]
    np.testing.assert_array_equal(a0["truth"], ainf["truth"])
    np.testing.assert_array_equal(a0["outcome"], a0["truth"])  # all real: the outcome is the real run
    np.testing.assert_array_equal(ainf["outcome"], ainf["imagined_mean"])  # none real: the imagined mean
    assert rinf["accepted_nmse_mean"] == pytest.approx(np.mean([c["nmse"] for c in rinf["candidates"]]))
    assert [c["policy"] for c in r0["candidates"]] == ["prbs", "sine", "constant", "prbs", "sine"]
    assert (root / "t0" / "tradeoff.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert r0["versions"]["torch"] and r0["config"]["seed"] == 0


def test_decision_matches_uncertainty_and_accepted_error_is_recomputed(setup, extremes):
    (r0, _), _ = extremes
    u = sorted(c["uncertainty"] for c in r0["candidates"])
    threshold = (u[1] + u[2]) / 2  # two accepted, three real
    out = setup["root"] / "mid"
    report, arrays = _explore(setup, out, "--threshold", repr(threshold))
    cands = report["candidates"]
    assert [c["real"] for c in cands] == [c["uncertainty"] > threshold for c in cands]
    assert report["real_runs"] == 3 and report["accepted"] == 2 and report["saved_runs"] == 2
    assert _files(out / "real") == {f"run-{c['index']:05d}.mcap" for c in cands if c["real"]}
    assert _files(out / "scoring") == {f"run-{c['index']:05d}.mcap" for c in cands if not c["real"]}

    model, state = checkpoint.load_model(setup["ckpt"])
    std = model.obs_std.numpy().astype(np.float64)
    columns = state["data"]["columns"]
    start = read(out / "start" / "run-00000.mcap").channel("/cstr/state").data
    errs = []
    for i, c in enumerate(cands):
        rec = read(c["file"])
        obs = np.concatenate([rec.channel(t).data[f].reshape(-1, n) for t, f, n in columns], 1).astype(np.float32)
        truth = obs[1:13]
        np.testing.assert_array_equal(truth, arrays["truth"][i])
        np.testing.assert_array_equal(rec.channel("/cstr/action").data["coolant_inlet_K"][:12].astype(np.float32),
                                      arrays["action"][i, :, 0])
        for k in ("Ca_mol_per_L", "T_K", "Tj_K"):  # every experiment starts where the context ended
            assert rec.metadata["initial_state"][k] == pytest.approx(start[k][7], rel=1e-12)
        err = float((((arrays["imagined_mean"][i].astype(np.float64) - truth) / std) ** 2).mean())
        assert c["nmse"] == pytest.approx(err, rel=1e-9)
        var = (arrays["imagined_std"][i].astype(np.float64) / std) ** 2
        assert c["uncertainty"] == pytest.approx(var.mean(), rel=1e-4)
        errs.append(err)
    accepted = [e for e, c in zip(errs, cands) if not c["real"]]
    assert report["accepted_nmse_mean"] == pytest.approx(np.mean(accepted), rel=1e-9)
    assert report["accepted_nmse_max"] == pytest.approx(max(accepted), rel=1e-9)
    assert report["all_nmse_mean"] == pytest.approx(np.mean(errs), rel=1e-9)
    curve = json.loads((out / "tradeoff.json").read_text())["points"]
    assert [p["real_runs"] for p in curve] == [5, 4, 3, 2, 1, 0]
    at = next(p for p in curve if p["real_runs"] == 3)
    assert at["accepted_nmse_mean"] == pytest.approx(np.mean(accepted), rel=1e-9)


def test_auto_threshold_is_calibrated_on_counted_real_runs(setup):
    out = setup["root"] / "auto"
    report, _ = _explore(setup, out, "--calibration", 4, "--tolerance", 0.2, "--risk", 0.25)
    cal = report["calibration"]
    assert report["threshold_source"] == "calibrated" and len(_files(out / "calibration")) == 4
    u, err = np.array(cal["uncertainty"]), np.array(cal["nmse"])
    expected = 0.0  # the largest calibration u whose accepted set has at most 25 % above 0.2
    for t in sorted(u):
        kept = err[u <= t]
        if (kept > 0.2).mean() <= 0.25:
            expected = t
    assert report["threshold"] == pytest.approx(expected, rel=0, abs=0)
    assert report["real_runs_total"] == report["real_runs"] + 4
    assert report["saved_runs"] == 5 - report["real_runs"] - 4
    assert report["real_runs"] == sum(c["uncertainty"] > expected for c in report["candidates"])
    # held-out recordings that exist already: windows of them calibrate for free
    report, _ = _explore(setup, setup["root"] / "auto-rec", "--calibration", 6, "--calibration-data", setup["data"])
    cal = report["calibration"]
    assert cal["source"] == "recordings" and cal["runs"] == 0 and len(cal["windows"]) == 6  # 1 per run of 80 steps
    assert not _files(setup["root"] / "auto-rec" / "calibration")
    u, err = np.array(cal["uncertainty"]), np.array(cal["nmse"])
    ok = [t for t in u if ((err[u <= t] > 0.1).mean() <= 0.1)]
    assert report["threshold"] == (max(ok) if ok else 0.0)
    assert report["real_runs_total"] == report["real_runs"] and report["saved_runs"] == 5 - report["real_runs"]


def test_calibrate_and_tradeoff_rules():
    u, err = np.array([1.0, 2.0, 3.0, 4.0]), np.array([0.05, 0.05, 0.5, 0.05])
    assert W.calibrate_uncertainty(u, err, 0.1, 0.0) == 2.0
    assert W.calibrate_uncertainty(u, err, 0.1, 0.25) == 4.0
    assert W.calibrate_uncertainty(u, err, 0.1, 0.2) == 2.0
    # ties go together
    assert W.calibrate_uncertainty(np.array([1.0, 1.0, 2.0]), np.array([0.5, 0.05, 0.05]), 0.1, 0.0) == 0.0
    assert W.calibrate_uncertainty(np.array([1.0]), np.array([0.5]), 0.1, 0.0) == 0.0
    curve = W.tradeoff(u, err, 0.1)
    assert [p["real_runs"] for p in curve] == [4, 3, 2, 1, 0]
    assert curve[0]["accepted_nmse_mean"] is None and curve[3]["accepted_nmse_mean"] == pytest.approx(0.2)
    assert curve[3]["accepted_over_tolerance"] == 1 and curve[4]["accepted_nmse_max"] == 0.5


def test_same_seed_same_figures_other_seed_other_candidates(setup, extremes):
    (r0, a0), (rinf, ainf) = extremes  # two processes, same seed
    for k in ("imagined_mean", "imagined_std", "truth", "action", "uncertainty", "nmse"):
        np.testing.assert_array_equal(a0[k], ainf[k])
    assert r0["tradeoff"] == rinf["tradeoff"]
    r2, a2 = _explore(setup, setup["root"] / "seed1", "--threshold", 0, "--seed", 1, "--candidates", 2)
    assert not np.array_equal(a2["action"], a0["action"][:2])
    assert r2["config"]["seed"] == 1 and read(r2["candidates"][0]["file"]).metadata["seed"] == 1
    assert r2["versions"]["worldmodel"] and r2["versions"]["plants"]


def test_reference_recording_and_ensemble(setup, tmp_path):
    ref = setup["data"] / "run-00002.mcap"
    second = _train(setup["data"], tmp_path / "model-b", seed=1)
    res = worldmodel("explore", setup["ckpt"], second, "--out", tmp_path / "ens", "--reference", ref,
                     "--threshold", "inf", *SMALL)
    assert res.returncode == 0, res.stderr
    report = json.loads((tmp_path / "ens" / "report.json").read_text())
    state = read(ref).channel("/cstr/state").data
    first = read(report["candidates"][0]["file"]).metadata
    for k in ("Ca_mol_per_L", "T_K", "Tj_K"):
        assert first["initial_state"][k] == pytest.approx(state[k][7], rel=1e-12)
    assert report["start"]["source"] == str(ref) and not (tmp_path / "ens" / "start").exists()
    # an ensemble pools its members' samples: the first member's are those it imagines alone
    models = [checkpoint.load_model(p)[0] for p in (setup["ckpt"], second)]
    _, st = checkpoint.load_model(setup["ckpt"])
    start = W.start_from_recording(ref, [tuple(c) for c in st["data"]["columns"]], st["data"]["action_topics"], 8)
    action = np.full((12, 1), 290.0, dtype=np.float32)
    both = W.imagine(models, start, action, 4, (0, 1))
    alone = W.imagine(models[:1], start, action, 4, (0, 1))
    assert both.shape == (8, 12, 69)
    np.testing.assert_array_equal(both[:4], alone)


def test_bad_input_is_one_line(setup, tmp_path):
    ckpt = setup["ckpt"]
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    broken = tmp_path / "broken.pt"
    broken.write_bytes(ckpt.read_bytes()[:2000])
    wide = tmp_path / "wide"
    assert worldmodel("simulate", "cstr", "--runs", 1, "--steps", 20, "--out", wide, "--quiet").returncode == 0
    sensors_only = _train(setup["data"], tmp_path / "sensors-only", obs=("/cstr/sensors",))
    cases = [
        (["--threshold", "-1"], 2, "--threshold"),
        (["--threshold", "nan"], 2, "--threshold"),
        (["--samples", "1"], 2, "--samples"),
        (["--risk", "2"], 2, "--risk"),
        (["--threshold", "1", "--calibration-data", setup["data"]], 2, "--calibration-data"),
        (["--reference", junk], 1, "not an MCAP file"),
        (["--reference", wide / "run-00000.mcap"], 1, "differ"),
        (["--reference", setup["data"] / "run-00000.mcap", "--context", "200"], 1, "context"),
    ]
    for args, code, text in cases:
        res = worldmodel("explore", ckpt, "--out", tmp_path / "x", *SMALL, *args)
        assert res.returncode == code and text in res.stderr, (args, res.stderr)
        assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    for ckpts, text in (([broken], "not a readable checkpoint"), ([ckpt, sensors_only], "other channels")):
        res = worldmodel("explore", *ckpts, "--out", tmp_path / "x", *SMALL)
        assert res.returncode == 1 and text in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    kept = tmp_path / "kept" / "report.json"  # a report of our own (other tests' may be on another worker)
    assert worldmodel("explore", ckpt, "--out", kept.parent, *SMALL, "--threshold", "inf").returncode == 0
    before = kept.read_bytes()
    res = worldmodel("explore", ckpt, "--out", kept.parent, *SMALL, "--threshold", "inf")
    assert res.returncode == 1 and "--overwrite" in res.stderr and kept.read_bytes() == before
    stale = tmp_path / "stale"
    (stale / "real").mkdir(parents=True)
    (stale / "real" / "run-00099.mcap").write_bytes(b"old")
    (stale / "report.json").write_text("{}")
    (stale / "notes.txt").write_text("not ours")
    assert worldmodel("explore", ckpt, "--out", stale, *SMALL, "--threshold", "inf", "--overwrite").returncode == 0
    assert json.loads((stale / "report.json").read_text())["real_runs"] == 0
    assert not (stale / "real").exists() and (stale / "notes.txt").exists()


def test_parser_families_match_the_workbench():
    from worldmodel.cli import explore

    assert explore.FAMILIES == W.FAMILIES
    res = worldmodel("explore", "--help")
    assert res.returncode == 0 and "--threshold" in res.stdout and "--calibration-data" in res.stdout
