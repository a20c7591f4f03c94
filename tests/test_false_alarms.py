"""False alarms per day: alarm episodes, their rate on normal operation and its interval, calibration to a target
rate, honest detection scoring (an episode that starts before the onset is false), on constructed score traces
(exact counts), a real tiny reactor model calibrated on simulated fault-free runs, and a dm_control recording on
its own clock (seconds)."""

import csv
import json
import math

import numpy as np
import pytest
import torch

from conftest import worldmodel
from plants.reactor import campaign, policies, sensors, simulate
from plants.recording import read
from worldmodel.config import DataConfig, ModelConfig, RunConfig, TrainConfig
from worldmodel.monitoring import episodes as E, filter as M, outcomes as O, score as MS
from worldmodel.monitoring.study import detection as D
from worldmodel.monitoring.batch import trace_runs
from worldmodel import checkpoint
from worldmodel.data import loader as TD
from worldmodel.training import trainer as T

TINY = ModelConfig(deter=32, hidden=32, embed=32, stoch=4, classes=4, encoder_units=32, decoder_units=32,
                   prior_recon=0.0)


def _brute(runs, thr, gap, dur, warmup):
    return sum(len(E.episodes(E.flagged(r, thr, warmup), gap, dur)) for r in runs)


def test_episodes_merge_gaps_and_drop_short_stretches():
    f = np.zeros(40, bool)
    f[[2, 3, 5, 9, 20, 30, 31, 32, 39]] = True
    assert E.episodes(f, merge_gap=1) == [(2, 5), (9, 9), (20, 20), (30, 32), (39, 39)]
    assert E.episodes(f, merge_gap=3) == [(2, 9), (20, 20), (30, 32), (39, 39)]
    assert E.episodes(f, merge_gap=3, min_duration=3) == [(2, 9), (30, 32)]
    assert E.flagged(np.array([9.0, 9.0, 1.0, np.nan, 3.0]), 2.0, warmup=1).tolist() == [False, True, False,
                                                                                        False, True]
    # hours on the recording's clock: from the first step after the warm-up to the end of the last sample
    t_ns = np.arange(100) * 6_000_000_000 + 7_000_000_000
    assert E.operation_hours(100, 6.0, 10, t_ns) == pytest.approx(90 * 6 / 3600)
    assert E.operation_hours(100, 6.0, 10) == pytest.approx(90 * 6 / 3600)


def test_the_rate_interval_is_garwoods_and_too_little_data_is_named():
    lo, hi = E.poisson_interval(0, 1.0)
    assert lo == 0 and hi == pytest.approx(3.6889, abs=1e-4)  # the classic upper bound for no event at 95 %
    lo, hi = E.poisson_interval(8, 200.0)
    assert (lo * 200, hi * 200) == (pytest.approx(3.4538, abs=1e-4), pytest.approx(15.7632, abs=1e-4))
    s = E.rate_summary(8, 200.0)
    assert s["per_day"] == pytest.approx(0.96) and s["per_day_ci"][1] == pytest.approx(24 * 15.7632 / 200, abs=1e-3)
    # enough: the upper bound at most twice the target; 8 episodes are the fewest that pin a rate down that well
    assert E.hours_needed(1.0) == pytest.approx(192.0) and E.hours_needed(24.0) == pytest.approx(8.0)
    assert E.enough_data(8, 200.0, 1.0) and not E.enough_data(4, 100.0, 1.0) and not E.enough_data(0, 20.0, 1.0)


def test_the_count_curve_and_the_calibrated_level_match_brute_force():
    rng = np.random.default_rng(0)
    runs = [np.convolve(rng.normal(size=300), np.ones(4) / 2, "same") for _ in range(40)]
    warm = [np.r_[np.full(10, np.nan), r[10:]] for r in runs]
    values, counts = E.count_curve(warm, merge_gap=3, min_duration=2)
    for j in rng.integers(0, len(values), 40):
        assert counts[j] == _brute(runs, values[j], 3, 2, 10)
    hours = 40 * 290 * 6 / 3600  # 0.1-min samples: 19.3 h
    got = E.calibrate_level([runs], hours, 12.0, 10, 3, 2)
    thr = got["thresholds"][0]
    allowed = 12.0 * hours / 24
    assert got["episodes"] == _brute(runs, thr, 3, 2, 10) <= allowed
    lower = values[values < thr][0]  # the next lower candidate threshold exceeds the target
    assert _brute(runs, lower, 3, 2, 10) > allowed
    assert got["hours"] == hours and got["per_day_ci"][0] <= got["per_day"] <= got["per_day_ci"][1]


def test_the_threshold_is_the_lowest_above_which_the_rate_never_exceeds_the_target():
    """Lowering a threshold can merge two episodes into one: the count is not monotone. The threshold is the
    lowest above which every threshold keeps to the target, not the lowest that happens to."""
    x = np.zeros(40)
    x[[10, 13]], x[[11, 12]] = 5.0, 4.0  # above 4: two episodes (10, 13); above 0: one (10-13)
    got = E.calibrate_level([[x]], hours=24.0, per_day=1.0, warmup=0, merge_gap=0)
    assert got["thresholds"] == [5.0] and got["episodes"] == 0
    # two statistics at one quantile level: a step is flagged where either is over its own threshold
    g = np.zeros(40)
    g[30] = 9.0
    got = E.calibrate_level([[x], [g]], hours=48.0, per_day=1.0, warmup=0, merge_gap=0)
    s_thr, g_thr = got["thresholds"]
    assert got["episodes"] == _union(x, g, s_thr, g_thr) <= 2


def _union(x, g, a, b):
    return len(E.episodes((x > a) | (g > b), 0))


def test_calibration_per_day_on_constructed_traces():
    rng = np.random.default_rng(2)
    cols = [("/a", "x", 1), ("/a", "y", 3)]
    traces = [M.Trace(rng.gamma(2.0, 1.0, 600), rng.normal(0, 0.3, (600, 4)), np.full((600, 4), 0.01),
                      np.zeros((600, 4)), np.zeros((600, 1)), np.zeros((600, 4))) for _ in range(30)]
    cfg = M.MonitorConfig(warmup=10, false_alarms_per_day=24.0, terms=("kl", "nll", "shift"), merge_gap=5)
    hours = [E.operation_hours(600, 6.0, 10)] * 30  # 29.5 h
    with pytest.raises(ValueError, match="hours"):
        MS.fit_calibration(traces, cols, cfg)
    cal = MS.fit_calibration(traces, cols, cfg, hours=hours)
    fields = M.fields_of(cols)
    flags = [E.flagged(MS.score_run(t, cal, fields)["smoothed"], cal.threshold, 10) for t in traces]
    count = sum(len(E.episodes(f, 5)) for f in flags)
    fa = cal.false_alarms
    assert fa["episodes"] == count <= 24.0 * sum(hours) / 24 and fa["hours"] == pytest.approx(sum(hours))
    assert fa["target_per_day"] == 24.0 and fa["enough"] == E.enough_data(count, sum(hours), 24.0)
    back = MS.Calibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    assert back.false_alarms == fa and back.config.per_day
    old = {**cal.to_dict(), "version": 2}
    with pytest.raises(ValueError, match="older monitor"):
        MS.Calibration.from_dict(old)
    # the two targets exclude each other; none given: one false alarm a day
    assert M.MonitorConfig().false_alarms_per_day == 1.0 and M.MonitorConfig().false_alarm_rate is None
    with pytest.raises(ValueError, match="not both"):
        M.MonitorConfig(false_alarm_rate=0.01, false_alarms_per_day=1.0)


def test_detection_is_scored_honestly_an_episode_before_onset_is_a_false_alarm():
    # run_metrics: the only stretch begins 11 samples before the onset and lasts past it: a miss and a false alarm
    sc = D.Scenario("f", "cooling_failure", 5.0, 5.0, 100, 0.1)  # onset at sample 50
    flag = np.zeros(100, bool)
    flag[39:70] = True
    m = D.run_metrics(flag, sc, warmup=5)
    assert m["delay_min"] is None and m["false_episodes"] == 1
    flag[80:83] = True  # a new episode after the onset: the detection, 3 min after it
    m = D.run_metrics(flag, sc, warmup=5)
    assert m["delay_min"] == pytest.approx(3.0) and m["false_episodes"] == 1
    assert D.run_metrics(flag, sc, warmup=5, merge_gap=10)["delay_min"] is None  # merged into the false one
    # the monitor's alarms on a clock of seconds
    t = np.arange(600) * 6.0

    def alarm(a, b, dur=1):
        return {"start_step": a, "start_s": t[a], "raised_s": t[a + dur - 1], "end_s": t[b]}

    rows = [O.score_episodes("n1", "normal", None, None, t, 6.0, [alarm(100, 110)], 30),
            O.score_episodes("n2", "normal", None, None, t, 6.0, [], 30),
            O.score_episodes("c1", "cooling_failure", 5.0, 1800.0, t, 6.0, [alarm(290, 310), alarm(320, 330)], 30),
            O.score_episodes("c2", "cooling_failure", 5.0, 1800.0, t, 6.0, [alarm(300, 400, 3)], 30),
            O.score_episodes("c3", "cooling_failure", 10.0, 1800.0, t, 6.0, [alarm(290, 400)], 30),
            O.score_episodes("d1", "sensor_drift", 0.1, 600.0, t, 6.0, [alarm(250, 260)], 30)]
    assert rows[2]["false_alarms_s"] == [1740.0] and rows[2]["delay_s"] == pytest.approx(120.0)
    assert rows[3]["delay_s"] == pytest.approx(12.0) and rows[3]["verdict"] == "detected"  # raised 2 steps late
    assert rows[4]["verdict"] == "missed" and rows[4]["false_alarms_s"] == [1740.0]
    assert rows[0]["normal_hours"] == pytest.approx(570 * 6 / 3600)
    assert rows[2]["normal_hours"] == pytest.approx((1800 - 180) / 3600)
    summary = O.summarise_episodes(rows)
    fa = summary["false_alarms"]
    hours = (2 * 570 * 6 + 3 * (1800 - 180) + (600 - 180)) / 3600
    assert fa["episodes"] == 3 and fa["hours"] == pytest.approx(hours)
    assert fa["per_day_ci"] == pytest.approx([24 * x for x in E.poisson_interval(3, hours)])
    cf = summary["faults"]["cooling_failure"]
    assert (cf["runs"], cf["detected"], cf["deadline_s"]) == (3, 2, 120.0)
    assert cf["within_deadline"] == pytest.approx(2 / 3)
    assert cf["median_delay_s"] == pytest.approx(120.0) and cf["p90_delay_s"] is None  # a miss is in the top tenth
    assert summary["faults"]["cooling_failure:5"]["within_deadline"] == 1.0
    assert summary["faults"]["sensor_drift"]["within_deadline"] == 1.0  # 15 min after its onset: within 20


def _train(data_dir, out, seq=32):
    ds = TD.load([data_dir], DataConfig(validation_fraction=0.25), seq=seq)
    cfg = RunConfig(TINY, DataConfig(validation_fraction=0.25),
                    TrainConfig(steps=30, batch=4, seq=seq, lr=3e-3, warmup=5, validate_every=30,
                                checkpoint_every=30, context=8, horizons=(1, 5)))
    T.train(ds, out, cfg, progress=False, log=lambda s: None)
    return out / "checkpoint.pt"


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_reactor_monitor_calibrates_on_simulated_fault_free_runs_and_scores_honestly(tmp_path):
    pi = policies.PolicyConfig("pi", setpoint_high_K=335.0)
    cfg = simulate.ReactorCampaign(steps=150, policy=pi, sensors=sensors.SensorConfig(n_wavelengths=64))
    campaign.run_campaign(cfg, tmp_path / "normal", runs=6, seed=1)
    ckpt = _train(tmp_path / "normal", tmp_path / "run")
    fault_cfg = simulate.ReactorCampaign(steps=150, policy=pi, sensors=sensors.SensorConfig(n_wavelengths=64),
                                         faults=("cooling_failure:20@8",))
    campaign.run_campaign(fault_cfg, tmp_path / "fault", runs=2, seed=5)
    out = tmp_path / "mon"
    args = ("monitor", ckpt, tmp_path / "fault", "--out", out, "--quiet", "--warmup", "20")
    # (without the innovation term and the margin: its per-reading CUSUMs, or a threshold below the target, count
    # no episode in this hour, which is "enough")
    short = worldmodel(*args, "--false-alarms-per-day", "48", "--calibration-hours", "1", "--terms", "kl", "nll",
                       "shift", "--held-out-confidence", "0")
    assert short.returncode == 1 and "--calibration-hours 4 or more" in short.stderr, short.stderr
    assert len(short.stderr.strip().splitlines()) == 1 and "monitor" not in checkpoint.load(ckpt)
    res = worldmodel(*args, "--false-alarms-per-day", "48", "--calibration-hours", "5")
    assert res.returncode == 0, res.stderr
    assert "fresh fault-free runs simulated from" in res.stdout
    stored = checkpoint.load(ckpt)["monitor"]
    fa = stored["false_alarms"]
    assert stored["version"] == MS.CALIBRATION_VERSION and len(stored["runs"]) == math.ceil(5 / (130 * 6 / 3600))
    assert fa["hours"] >= 5 and fa["episodes"] <= 48 * fa["hours"] / 24 and fa["enough"]
    assert fa["per_day_ci"][0] <= fa["per_day"] <= fa["per_day_ci"][1]
    report = json.loads((out / "alarms.json").read_text())
    assert report["calibration"]["false_alarms"] == fa
    for run, judged in zip(report["runs"], report["scoring"]["runs"]):
        onset = next(g["t_s"] for g in run["ground_truth"] if g["kind"] == "fault")
        assert onset == 480.0 and judged["onset_s"] == 480.0
        starts = [a["start_s"] for a in run["alarms"]]
        assert judged["false_alarms_s"] == [s for s in starts if s < onset]
        after = [a for a in run["alarms"] if a["start_s"] >= onset]
        assert judged["delay_s"] == (after[0]["raised_s"] - onset if after else None)
        rows = _rows(out / f"{run['name']}.scores.csv")
        assert run["clock"] == {"sample_period_s": 6.0, "minutes": True}
        assert [float(r["t_s"]) for r in rows] == pytest.approx(np.arange(150) * 6.0)
        assert list(rows[0]) == ["step", "t_s", "kl", "score", "smoothed", "threshold", "flag"]
        assert all(a["start_min"] == pytest.approx(a["start_s"] / 60) for a in run["alarms"])
    cf = report["scoring"]["faults"]["cooling_failure"]
    assert cf["runs"] == 2 and cf["deadline_s"] == 120.0
    again = worldmodel(*args, "--false-alarms-per-day", "48", "--overwrite")
    assert again.returncode == 0 and "calibrated" not in again.stdout, again.stderr  # the stored one
    state = checkpoint.load(ckpt)  # an older monitor's calibration: made again, said so
    state["monitor"]["version"] = 2
    checkpoint.save(ckpt, {k: v for k, v in state.items() if k not in ("format", "version")})
    old = worldmodel(*args, "--false-alarms-per-day", "48", "--calibration-hours", "5", "--overwrite")
    assert old.returncode == 0 and "older monitor" in old.stderr and "calibrated on" in old.stdout, old.stderr
    # a margin: calibrated below the target, so that 5 new hours stay within it with probability 0.8; stated
    plain = checkpoint.load(ckpt)["monitor"]
    margin = worldmodel(*args, "--false-alarms-per-day", "48", "--calibration-hours", "5", "--overwrite",
                        "--held-out-confidence", "0.8", "--held-out-hours", "5", "--terms", "kl", "nll", "shift",
                        "innovation")
    assert margin.returncode == 0 and "with probability 0.8" in margin.stdout, margin.stderr
    stored = checkpoint.load(ckpt)["monitor"]
    fa = stored["false_alarms"]
    assert fa["target_per_day"] == 48 and fa["confidence"] == 0.8 and fa["held_out_hours"] == 5
    assert fa["calibrated_per_day"] == pytest.approx(E.margin_rate(48, 0.8, fa["hours"], 5))
    assert fa["episodes"] <= fa["calibrated_per_day"] * fa["hours"] / 24 < 48 * fa["hours"] / 24
    assert stored["config"]["terms"] == ["kl", "nll", "shift", "innovation"] and stored["cusum"] is not None
    assert plain["false_alarms"]["confidence"] == 0.8  # the default margin, for 200 / 48 new hours
    assert plain["false_alarms"]["calibrated_per_day"] == pytest.approx(
        E.margin_rate(48, 0.8, plain["false_alarms"]["hours"], 200 / 48))
    refused = worldmodel(*args, "--calibration-hours", "5", "--overwrite", "--false-alarm-rate", "0.01",
                         "--held-out-confidence", "0.8")
    assert refused.returncode == 2 and "per-day target" in refused.stderr, refused.stderr
    report = json.loads((out / "alarms.json").read_text())
    assert all("cusum_contributions" in a for run in report["runs"] for a in run["alarms"])


def test_dm_control_recording_is_monitored_on_its_own_clock(tmp_path):
    for name, seed in (("train", 0), ("normal", 1), ("watch", 2)):
        res = worldmodel("simulate", "dmc:cartpole-swingup", "--runs", 3, "--steps", 100, "--seed", seed, "--out",
                         tmp_path / name, "--quiet")
        assert res.returncode == 0, res.stderr
    ckpt = _train(tmp_path / "train", tmp_path / "run", seq=16)
    model, state = checkpoint.load_model(ckpt)  # the batched calibration filter gives every run its own trace
    ds = TD.load([tmp_path / "normal"], DataConfig(), seq=16)
    cfg = M.MonitorConfig(samples=4)
    runs = [(e.obs, e.action) for e in ds.train + ds.val]
    with torch.no_grad():
        for one, many in zip([M.trace_run(model, o, a, cfg) for o, a in runs], trace_runs(model, runs, cfg)):
            for k in ("kl", "resid", "spread", "pred", "innovation", "recon"):
                np.testing.assert_allclose(getattr(one, k), getattr(many, k), rtol=1e-4, atol=1e-4, err_msg=k)
    out = tmp_path / "mon"
    base = ("monitor", ckpt, tmp_path / "watch", "--out", out, "--quiet", "--warmup", "10")
    res = worldmodel(*base)
    assert res.returncode == 2 and "cannot be re-simulated" in res.stderr and "--calibration-data" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    res = worldmodel(*base, "--calibration-data", tmp_path / "normal")  # 2.7 s of normal operation
    assert res.returncode == 1 and "above twice the target" in res.stderr, res.stderr
    res = worldmodel(*base, "--calibration-data", tmp_path / "normal", "--false-alarm-rate", "0.3")
    assert res.returncode == 0, res.stderr
    report = json.loads((out / "alarms.json").read_text())
    assert report["calibration"]["false_alarms"]["hours"] == pytest.approx(3 * 90 * 0.01 / 3600)
    alarms = 0
    for run in report["runs"]:
        rec = read(tmp_path / "watch" / f"{run['name']}.mcap")
        t_s = rec.channel("/obs").t_ns / 1e9
        rows = _rows(out / f"{run['name']}.scores.csv")
        assert list(rows[0])[:2] == ["step", "t_s"] and run["clock"] == {"sample_period_s": 0.01, "minutes": False}
        np.testing.assert_allclose([float(r["t_s"]) for r in rows], t_s, rtol=0, atol=1e-12)
        for a in run["alarms"]:
            assert a["start_s"] == t_s[a["start_step"]] and a["end_s"] == t_s[a["end_step"]]
            assert "start_min" not in a
            alarms += 1
        assert report["scoring"]["runs"][report["runs"].index(run)]["normal_hours"] == pytest.approx(
            (t_s[-1] - t_s[10] + 0.01) / 3600)
    assert alarms > 0  # a 30 % per-sample rate flags plenty


def test_the_margin_calibrates_below_the_target_so_that_held_out_operation_stays_within_it():
    """``episodes.margin_rate``: the negative-binomial count of a held-out stretch, for a threshold calibrated on
    finite data, checked against its two stages simulated: the threshold's true rate after R' x 200 / 24
    calibration episodes (Gamma), then the held-out count at that rate (Poisson), within the target in the stated
    share of trials."""
    from worldmodel.monitoring import episodes as E

    r = E.margin_rate(1.0, 0.9, 200.0, 200.0)
    assert 0.4 < r < 0.55 and E.margin_rate(1.0, 0.8, 200.0, 200.0) > r
    assert E.margin_rate(1.0, 0.9, 2000.0, 200.0) > r  # a better-known threshold needs less margin
    with pytest.raises(E.MarginError, match="allows 0 episode"):
        E.margin_rate(0.1, 0.9, 200.0, 200.0)
    with pytest.raises(E.MarginError, match="calibrate on more hours"):
        E.margin_rate(1.0, 0.8, 5.0, 200.0)  # 5 h pin the threshold's rate down too loosely for 200 new hours
    rng = np.random.default_rng(0)
    true = rng.gamma(r * 200 / 24 + 0.5, 1.0, 200_000) / (200 / 24)
    held = rng.poisson(true * 200 / 24)
    assert np.mean(held <= 8) == pytest.approx(0.9, abs=0.01)
    fa = E.FalseAlarms.of(3, 200.0, 1.0, margin=(r, 0.9, 200.0))
    back = E.FalseAlarms.from_dict(fa.to_dict())
    assert back == fa and back.calibrated_per_day == r and back["confidence"] == 0.9
    assert E.FalseAlarms.from_dict({**fa.to_dict(), "calibrated_per_day": None}).confidence == 0.9
    old = {k: v for k, v in fa.to_dict().items() if k not in ("calibrated_per_day", "confidence", "held_out_hours")}
    assert E.FalseAlarms.from_dict(old).calibrated_per_day == 1.0  # stored before the margin: at the target
