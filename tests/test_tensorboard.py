"""TensorBoard curves of training, read back with TensorBoard's own reader: the tags, one value per logged step,
and a resume that continues the same curves (the steps a killed run logged after its checkpoint purged)."""

from __future__ import annotations

import json
import math
import time

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from conftest import worldmodel
from worldmodel.training.tensorboard import Curves, tag

TRAIN = ["--steps", "30", "--batch", "2", "--seq", "16", "--deter", "16", "--hidden", "16", "--stoch", "4",
         "--classes", "4", "--warmup", "1", "--validate-every", "15", "--context", "4", "--quiet"]


def curves(logdir) -> dict[str, list[tuple[int, float]]]:
    acc = EventAccumulator(str(logdir), size_guidance={"scalars": 0})
    acc.Reload()
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}


def test_train_writes_the_curves(tiny_reactor, tmp_path):
    run = tmp_path / "run"
    res = worldmodel("train", tiny_reactor, "--out", run, *TRAIN)
    assert res.returncode == 0, res.stderr
    got = curves(run)
    for t in ("loss/total", "loss/kl_dyn", "loss/kl_rep", "loss/recon", "loss/forecast", "loss/open", "kl/per_step",
              "kl/free_bits_share", "error/forecast", "opt/grad_norm", "opt/lr", "speed/steps_per_s",
              "speed/data_wait_fraction", "val/loss", "val/kl", "val/mean/h1", "val/T_K/h1", "val/P_kPa/h1"):
        assert t in got, (t, sorted(got))
    assert [s for s, _ in got["loss/total"]] == [1, 10, 20, 30]
    assert [s for s, _ in got["val/T_K/h1"]] == [15, 30]
    assert 0.0 <= min(v for _, v in got["kl/free_bits_share"]) and max(v for _, v in got["kl/free_bits_share"]) <= 1
    assert all(v > 0 for _, v in got["speed/steps_per_s"])
    # the same numbers as metrics.jsonl
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    logged = {r["step"]: r for r in records if "loss" in r}
    for step, value in got["loss/total"]:
        assert math.isclose(value, logged[step]["loss"], rel_tol=1e-6)
    val = {r["step"]: r for r in records if r.get("validation")}
    (name,) = [n for n in val[30]["readings"] if n.endswith("T_K")]
    assert math.isclose(dict(got["val/T_K/h1"])[30], val[30]["readings"][name]["1"], rel_tol=1e-6)


def test_logdir_and_no_tensorboard(tiny_reactor, tmp_path):
    res = worldmodel("train", tiny_reactor, "--out", tmp_path / "a", "--logdir", tmp_path / "logs", *TRAIN)
    assert res.returncode == 0, res.stderr
    assert "loss/total" in curves(tmp_path / "logs") and not list((tmp_path / "a").glob("events.out.tfevents*"))
    res = worldmodel("train", tiny_reactor, "--out", tmp_path / "b", "--no-tensorboard", *TRAIN)
    assert res.returncode == 0, res.stderr
    assert not list((tmp_path / "b").glob("events.out.tfevents*")) and (tmp_path / "b" / "checkpoint.pt").exists()


def test_a_resume_continues_the_curves(tiny_reactor, tmp_path):
    run = tmp_path / "run"
    env = {"WORLDMODEL_TEST_SIGINT_AT_STEP": "17"}  # Ctrl-C in step 17: the checkpoint of step 16
    res = worldmodel("train", tiny_reactor, "--out", run, *TRAIN, env=env)
    assert res.returncode != 0
    res = worldmodel("train", tiny_reactor, "--out", run, "--resume", *TRAIN)
    assert res.returncode == 0, res.stderr
    got = curves(run)
    assert [s for s, _ in got["loss/total"]] == [1, 10, 20, 30]
    assert [s for s, _ in got["val/loss"]] == [15, 30]


def test_the_purge_drops_what_a_killed_run_logged_after_its_checkpoint(tmp_path):
    first = Curves(tmp_path, 0)
    for step in (1, 10, 20, 30):  # a run killed after logging step 30, its checkpoint from step 15
        first.train(step, {"loss": 1.0, "kl": 2.0})
    first.close()
    # TensorBoard reads a folder's event files in name order, names that start with the second they were made:
    # a resume is a later process, here a later second (within one it would sort by a per-process counter)
    time.sleep(1.1)
    resumed = Curves(tmp_path, start_step=15)
    for step in (20, 30, 40):
        resumed.train(step, {"loss": 0.5, "kl": 2.0})
    resumed.close()
    assert curves(tmp_path)["loss/total"] == [(1, 1.0), (10, 1.0), (20, 0.5), (30, 0.5), (40, 0.5)]


def test_tags():
    assert [tag(k) for k in ("loss", "kl_dyn", "recon/sensors", "mse/open", "kl", "kl_free_share", "lr")] == [
        "loss/total", "loss/kl_dyn", "loss/recon/sensors", "error/open", "kl/per_step", "kl/free_bits_share", "opt/lr"]
