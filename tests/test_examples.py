"""The fault-detection example end to end at toy sizes: it simulates, trains, calibrates, scores and reports."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_fault_detection_example_runs_and_reports(tmp_path):
    out = tmp_path / "fd"
    args = [sys.executable, str(EXAMPLES / "fault_detection.py"), "--out", str(out), "--train-runs", "8",
            "--calibration-runs", "2", "--test-normal-runs", "2", "--onsets", "1", "--steps", "150",
            "--kinds", "cooling_failure", "sensor_bias", "--train-steps", "20", "--deter", "16", "--stoch", "4",
            "--classes", "4", "--warmup", "10", "--curve-hours", "3", "--heldout-hours", "2"]
    res = subprocess.run(args + ["--results", str(tmp_path / "results.md")], capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    assert len(list((out / "normal-calibration").glob("run-*.mcap"))) == 2
    report = json.loads((out / "fault_detection.json").read_text())
    assert set(report["faults"]) == {"cooling_failure", "sensor_bias"}
    assert {"wm_surprise", "wm_cusum", "arx_cusum", "ekf_cusum", "pca_t2", "pca_spe", "dpca_t2", "arx_residual"} <= set(
        report["false_alarm_rate"])
    assert report["setup"]["calibration_runs"] == 2 + 2  # the 2 held out of the 8 training runs, and 2 more
    assert report["setup"]["monitor"]["terms"] == ["kl", "nll", "shift"]  # wm_surprise's; wm_combined adds one
    assert (out / "fault_detection.png").stat().st_size > 10_000
    assert "targets (wm_surprise):" in res.stdout
    # the trade-off curve: one row per detector, budget and fault kind; every detector calibrated to every budget
    # on the same >= 3 normal hours, within its budget there, its thresholds falling as the budget grows
    assert (out / "fault_curve.png").stat().st_size > 10_000
    with open(out / "fault_curve.csv") as f:
        rows = list(csv.DictReader(f))
    dets = ["wm_surprise", "wm_cusum", "wm_combined", "wm_parity", "ekf_cusum", "arx_cusum", "pca_t2", "pca_spe",
            "dpca_t2", "dpca_spe"]
    budgets = [0.1, 0.3, 1, 3, 10, 30, 100]
    curve = json.loads((out / "fault_curve.json").read_text())
    assert sorted((r["detector"], float(r["budget_per_day"]), r["kind"]) for r in rows) == sorted(
        (d, float(b), k) for d in dets for b in budgets for k in ("cooling_failure", "sensor_bias"))
    assert curve["budgets"] == budgets and curve["margin_targets"] == {}  # 2 held-out hours allow no episode at 1
    mags = {(r["kind"], r["magnitude"]) for r in curve["by_magnitude"]}  # one row per kind and magnitude
    assert len(mags) == len(curve["by_magnitude"]) and {k for k, _ in mags} == {"cooling_failure", "sensor_bias"}
    assert all(0 <= r["bound"] <= 1 and {"wm_surprise", "ekf_cusum"} <= set(r) for r in curve["by_magnitude"])
    assert "no margin for held-out confidence 0.8" in res.stdout
    assert curve["calibration_hours"] >= 3 and curve["heldout_hours"] >= 2
    assert set(curve["targets"]) == {"wm_surprise", "wm_cusum", "wm_combined", "wm_parity"}  # each candidate's
    goals = {t["name"]: t for t in curve["targets"]["wm_cusum"]}  # at 1 a day, on 2 held-out hours: short of 200
    assert not goals["held-out normal hours"]["met"] and "targets at 1 false alarm(s) per day" in res.stdout
    assert 0 <= goals["cooling_failure: within 2 min"]["bound"] <= 1
    seeds = subprocess.run([sys.executable, str(EXAMPLES / "fault_detection_seeds.py"), str(out), str(out),
                            "--detector", "wm_parity"], capture_output=True, text=True, timeout=120)
    assert seeds.returncode == 0, seeds.stderr
    (line,) = [x for x in seeds.stdout.splitlines() if x.startswith("| held-out normal hours |")]
    assert line.endswith("| no |")  # 2 hours held out, short of the 200 asked, by both "seeds"
    bad = subprocess.run([sys.executable, str(EXAMPLES / "fault_detection_seeds.py"), str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 1 and bad.stderr.startswith("fault_detection_seeds: error: ")
    assert len(list((out / "normal-curve").glob("run-*.mcap"))) > 0
    for d in dets:
        these = sorted((r for r in curve["rows"] if r["detector"] == d and r["kind"] == "sensor_bias"),
                       key=lambda r: r["budget_per_day"])
        assert [r["budget_per_day"] for r in these] == budgets
        assert all(r["cal_hours"] == curve["calibration_hours"] for r in these)
        assert all(r["cal_per_day"] <= r["budget_per_day"] + 1e-9 for r in these), these
        for a, b in zip(these, these[1:]):
            assert all(tb <= ta for ta, tb in zip(a["thresholds"], b["thresholds"])), (a, b)
        assert not these[0]["cal_enough"]  # 0.1 a day on 3 hours: marked as resting on too little
    section = (tmp_path / "results.md").read_text()
    assert "<!-- results:fault-detection-curve-seed-0 -->" in section and "| wm_surprise | 1 |" in section
    # every fault run has its fault-free twin; a 1-5 K bias or a 5-20 K coolant step is far beyond the noise
    assert len(list((out / "fault-free").glob("*.mcap"))) == len(list((out / "faults").glob("*.mcap"))) == 4
    assert all(b["fdr"] > 0.9 for b in report["bound"]["faults"].values()), report["bound"]["faults"]
    again = subprocess.run(args + ["--reuse"], capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and "training" not in again.stdout, again.stderr[-2000:]
    assert json.loads((out / "fault_detection.json").read_text())["faults"] == report["faults"]
    # a corrupt checkpoint: one line, exit 1, and the report already written stays as it was
    written = (out / "fault_detection.json").read_bytes()
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    bad = subprocess.run(args + ["--reuse", "--checkpoint", str(corrupt)], capture_output=True, text=True, timeout=600)
    assert bad.returncode == 1 and "Traceback" not in bad.stderr, bad.stderr[-2000:]
    assert bad.stderr.strip().splitlines()[-1].startswith("fault_detection: error: ")
    assert (out / "fault_detection.json").read_bytes() == written


def test_fault_detection_example_refuses_a_missing_checkpoint_before_simulating(tmp_path):
    res = subprocess.run([sys.executable, str(EXAMPLES / "fault_detection.py"), "--out", str(tmp_path / "fd"),
                          "--checkpoint", str(tmp_path / "none.pt")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "--checkpoint" in res.stderr.strip().splitlines()[-1] and not (tmp_path / "fd").exists()


def test_prediction_floor_scores_the_physics_forecast_beside_an_evaluation(tmp_path):
    """A tiny evaluation of a tiny model, then the physics forecast on its windows: with known disturbances its
    one-step error is the instruments' noise over the training spread, computed here from the sensor sigmas."""

    import numpy as np

    from plants.reactor import campaign, sensors, simulate
    from worldmodel.cli import main
    from worldmodel.config import DataConfig, ModelConfig, RunConfig, TrainConfig
    from worldmodel.data.loader import load
    from worldmodel.checkpoint import load_model
    from worldmodel.training.trainer import train

    data = tmp_path / "reactor"
    scfg = sensors.SensorConfig(n_wavelengths=64)
    campaign.run_campaign(simulate.ReactorCampaign(steps=100, sensors=scfg), data, runs=6, seed=3)
    cfg = RunConfig(ModelConfig(deter=16, hidden=16, embed=16, stoch=4, classes=4, encoder_units=16,
                                decoder_units=16), DataConfig(validation_fraction=0.34),
                    TrainConfig(steps=10, batch=4, seq=16, warmup=2, context=8, horizons=(1,), validate_every=10,
                                checkpoint_every=10))
    train(load([data], cfg.data, cfg.train.seq), tmp_path / "m", cfg, progress=False, log=lambda s: None)
    report = tmp_path / "report"
    assert main(["evaluate", str(tmp_path / "m"), str(data), "--context", "8", "--horizon", "30", "--out",
                 str(report), "--quiet"]) == 0
    res = subprocess.run([sys.executable, str(EXAMPLES / "prediction_floor.py"), str(report)], capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    floor = json.loads((report / "floor.json").read_text())
    known = floor["models"]["physics, known disturbances"]["nmse_dims"]["mean"]  # per dimension, as the noise
    assert {"persistence", "physics, held disturbances"} <= set(floor["models"])
    std = load_model(tmp_path / "m" / "checkpoint.pt")[0].obs_std.numpy()
    sigma = np.array([scfg.sigma(n) for n in sensors.SCALARS] + [scfg.spectrum_sigma_AU] * 64)
    noise = float(np.mean(sigma ** 2 / std ** 2))
    assert 0.7 * noise < known[0] < 1.6 * noise, (known[0], noise)
    assert known[0] < floor["models"]["persistence"]["nmse_dims"]["mean"][0]
    physics = floor["models"]["physics, known disturbances"]  # scored per reading too, as the report's models
    assert set(physics["readings"]) == set(floor["data"]["readings"]) and len(physics["readings"]) == 6
    assert physics["nmse"]["mean"][0] == pytest.approx(
        np.mean([r["nmse"]["mean"][0] for r in physics["readings"].values()]))
    assert (report / "floor.png").stat().st_size > 10_000 and "physics, known disturbances" in res.stdout
    bad = subprocess.run([sys.executable, str(EXAMPLES / "prediction_floor.py"), str(data / "run-00000.mcap")],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "bad.pt").write_bytes(b"not a checkpoint")
    edited = json.loads((report / "metrics.json").read_text())
    edited["checkpoints"][0]["path"] = str(corrupt / "bad.pt")
    (corrupt / "metrics.json").write_text(json.dumps(edited))
    bad = subprocess.run([sys.executable, str(EXAMPLES / "prediction_floor.py"), str(corrupt)], capture_output=True,
                         text=True, timeout=300)
    assert bad.returncode == 2 and "not a readable checkpoint" in bad.stderr and "Traceback" not in bad.stderr
    assert not (corrupt / "floor.json").exists()


def test_parameter_reference_flags_the_true_multipliers_deficit(tmp_path):
    import numpy as np

    from worldmodel.cli import main

    out = tmp_path / "fd"
    common = ["--steps", "150", "--policy", "pi", "--quiet"]
    assert main(["simulate", "cstr", "--runs", "3", "--seed", "0", "--out", str(out / "normal"), *common]) == 0
    (out / "faults").mkdir()
    for spec in ("catalyst_decay:0.05@5", "fouling:0.05@5"):
        kind = spec.split(":")[0]
        assert main(["simulate", "cstr", "--runs", "1", "--seed", "1", "--fault", spec, "--out", str(tmp_path / kind),
                     *common]) == 0
        (tmp_path / kind / "run-00000.mcap").rename(out / "faults" / f"{kind}.mcap")
    script = [sys.executable, str(EXAMPLES / "parameter_reference.py")]
    res = subprocess.run(script + [str(out), "--persist", "1", "10"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    report = json.loads((out / "parameter_reference.json").read_text())
    assert set(report["faults"]) == {"catalyst_decay", "fouling"} and report["normal_runs"] == 3
    for kind, factor in (("catalyst_decay", "k_factor"), ("fouling", "UA_factor")):
        ref = report["faults"][kind]
        assert ref["factor"] == factor and set(ref["by_persistence"]) == {"1", "10"}
        # the factor decays as exp(-0.05 t) from the onset (5 min; 10 min follow): flagged from the time it passes
        # the deepest normal deficit on (normal deactivation spikes; mixing bursts only raise UA: threshold 0)
        one = ref["by_persistence"]["1"]
        t_star = -np.log(1 - one["threshold"]) / 0.05
        assert one["threshold"] >= 0 and (kind == "catalyst_decay" or one["threshold"] == 0), one
        assert one["delay_min"] <= t_star + 0.11 and one["fdr"] >= (10 - t_star - 0.1) / 10, (one, t_star)
        assert ref["by_persistence"]["10"]["threshold"] <= one["threshold"]  # a lasting deficit is a rarer one
    bad = subprocess.run(script + [str(tmp_path / "none")], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and bad.stderr.strip().startswith("parameter_reference: error: ")
    assert "Traceback" not in bad.stderr
