"""Data-parallel training under torchrun with 2 CPU processes (gloo): replicas stay identical, the loss falls."""

import json
import os
import subprocess
import sys
from pathlib import Path

from plants.reactor import campaign, sensors, simulate


def test_two_process_ddp_keeps_replicas_identical(tmp_path):
    data = tmp_path / "data"
    campaign.run_campaign(simulate.ReactorCampaign(steps=80, sensors=sensors.SensorConfig(n_wavelengths=64)),
                          data, runs=5, seed=4)
    out = tmp_path / "run"
    torchrun = Path(sys.executable).parent / "torchrun"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    res = subprocess.run([str(torchrun), "--standalone", "--nproc_per_node=2", "-m", "worldmodel.cli", "train",
                          str(data), "--out", str(out), "--steps", "40", "--batch", "4", "--seq", "16",
                          "--deter", "32", "--hidden", "32", "--stoch", "4", "--classes", "4", "--lr", "0.002",
                          "--warmup", "5", "--validate-every", "40", "--context", "4", "--quiet"],
                         capture_output=True, text=True, timeout=600, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    spread = [r["replica_max_abs_diff"] for r in records if "replica_max_abs_diff" in r]
    assert spread == [0.0], spread
    # the anchored loss is scale-free (normalised by running error medians), so its plain errors must fall
    errors = [r["mse/forecast"] for r in records if "mse/forecast" in r]
    assert len(errors) >= 2 and errors[-1] < 0.8 * errors[0], errors
    assert (out / "checkpoint.pt").exists()
