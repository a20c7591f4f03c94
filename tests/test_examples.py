"""The fault-detection example end to end at toy sizes: it simulates, trains, calibrates, scores and reports."""

import json
import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_fault_detection_example_runs_and_reports(tmp_path):
    out = tmp_path / "fd"
    args = [sys.executable, str(EXAMPLES / "fault_detection.py"), "--out", str(out), "--train-runs", "8",
            "--calibration-runs", "2", "--test-normal-runs", "2", "--onsets", "1", "--steps", "150",
            "--kinds", "cooling_failure", "sensor_bias", "--train-steps", "20", "--deter", "16", "--stoch", "4",
            "--classes", "4", "--warmup", "10"]
    res = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    assert len(list((out / "normal-calibration").glob("run-*.mcap"))) == 2
    report = json.loads((out / "fault_detection.json").read_text())
    assert set(report["faults"]) == {"cooling_failure", "sensor_bias"}
    assert {"wm_surprise", "pca_t2", "pca_spe", "dpca_t2", "arx_residual"} <= set(report["false_alarm_rate"])
    assert report["setup"]["calibration_runs"] == 2 + 2  # the 2 held out of the 8 training runs, and 2 more
    assert report["setup"]["monitor"]["terms"] == ["kl", "nll", "shift"]
    assert (out / "fault_detection.png").stat().st_size > 10_000
    assert "targets (wm_surprise):" in res.stdout
    again = subprocess.run(args + ["--reuse"], capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and "training" not in again.stdout, again.stderr[-2000:]
    assert json.loads((out / "fault_detection.json").read_text())["faults"] == report["faults"]
