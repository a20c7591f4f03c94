"""The trade-off curve's calibration per budget and its honest judgement, on statistics with known episodes."""

import numpy as np

from worldmodel.monitoring.study import tradeoff

DT = 6.0  # seconds per sample, the reactor's clock


def _run(name, stat, onset_s=None, kind="normal"):
    t = np.arange(len(stat)) * DT
    return tradeoff.Run(name, kind, None, onset_s, t, DT, {"d": [np.asarray(stat, float)]})


def test_budgets_calibrate_on_the_normal_runs_and_a_pre_onset_episode_is_no_detection():
    rng = np.random.default_rng(0)
    normal = [rng.normal(size=600) for _ in range(40)]  # 40 runs of an hour
    hours = sum((len(s) - 10) * DT / 3600 for s in normal)
    cals = tradeoff.calibrate_detectors({"d": [normal]}, hours, (1.0, 100.0), 10, merge_gap=2)
    low, high = cals["d"]
    assert low["per_day"] <= 1.0 and high["per_day"] <= 100.0 and high["per_day"] > 10
    assert high["thresholds"][0] < low["thresholds"][0]
    assert not low["enough"]  # 40 hours cannot pin down one a day
    fault = np.zeros(600)
    fault[300:] = 50.0  # far over every threshold from the onset on
    early = fault.copy()
    early[297:300] = 50.0  # the same, but its alarm starts 3 samples before the onset
    runs = [_run("hit", fault, 300 * DT, "sensor_bias"), _run("early", early, 300 * DT, "sensor_bias"),
            _run("quiet", np.zeros(600))]
    rows = tradeoff.judge(runs, cals, (1.0, 100.0), 10, merge_gap=2)
    assert not any(r["saturated"] for r in rows)  # not at 1 a day either, where 40 hours allow one episode
    flat = [np.r_[np.zeros(10), np.full(590, 5.0)] for _ in range(40)]  # one value: one alarm a run, 24 a day
    always = tradeoff.calibrate_detectors({"d": [flat]}, hours, (100.0,), 10, merge_gap=2)
    assert tradeoff.judge(runs, always, (100.0,), 10, merge_gap=2)[0]["saturated"]
    assert [(r["budget_per_day"], r["kind"]) for r in rows] == [(1.0, "sensor_bias"), (100.0, "sensor_bias")]
    for r in rows:
        assert r["runs"] == 2 and r["detected"] == 1 and r["within_deadline"] == 0.5
        assert r["median_delay_s"] == 0.0  # the lower of the two: the hit, raised at the onset
        assert r["heldout_episodes"] == 1  # the early alarm, counted false
        hours_held = (600 - 10) * DT / 3600 + 2 * (300 - 10) * DT / 3600
        assert abs(r["heldout_hours"] - hours_held) < 1e-9
    text = tradeoff.markdown(rows)
    assert text.count("\n") == 3 and "| d | 1 | 39* |" in text
    assert tradeoff.to_csv(rows).splitlines()[0].split(",") == list(tradeoff.COLUMNS)


def _row(det, kind, share, delay_s, per_day=0.5, high=1.5, hours=250.0):
    return {"detector": det, "budget_per_day": 1.0, "kind": kind, "within_deadline": share, "median_delay_s": delay_s,
            "heldout_per_day": per_day, "heldout_ci_high": high, "heldout_hours": hours, "saturated": False,
            "deadline_s": 120.0 if kind != "fouling" else 1200.0}


def test_targets_judge_shares_delays_against_the_best_classical_and_the_stuck_valve_on_its_detectable_runs():
    rows = [_row("wm", "sensor_bias", 0.96, 12.0), _row("pca", "sensor_bias", 0.5, 60.0),
            _row("spe", "sensor_bias", 0.9, 20.0),  # the best classical: the higher share, its delay 20 s
            _row("wm", "stuck_valve", 0.25, 90.0), _row("pca", "stuck_valve", 0.0, None),
            _row("wm", "fouling", 0.85, 300.0), _row("pca", "fouling", 0.9, 500.0)]
    t = {x["name"]: x for x in tradeoff.targets(rows, 1.0, "wm", ["pca", "spe"], reachable={"stuck_valve": 0.4})}
    assert t["held-out normal hours"]["met"] and t["false alarms / day"]["met"]
    assert t["false alarms / day, upper 95 %"]["met"]
    assert t["sensor_bias: within 2 min"]["met"] and t["sensor_bias: within 2 min"]["value"] == 0.96
    delay = t["sensor_bias: median delay / best classical's"]
    # 12 s against spe's 20 s: not half
    assert delay["value"] == 0.6 and not delay["met"] and delay["reference"] == "spe"
    assert not t["stuck_valve: within 2 min"]["met"] and t["stuck_valve: within 2 min"]["bound"] == 0.4
    assert t["stuck_valve: median delay / best classical's"]["met"]  # pca misses more than half
    assert t["fouling: within 20 min"]["met"]
    assert t["fouling: median delay / best classical's"]["value"] == 0.6
    # judged on the stuck-valve runs the bound can flag half of: here every one detected in time
    only = tradeoff.targets(rows, 1.0, "wm", ["pca"], detectable=[_row("wm", "stuck_valve", 1.0, 30.0)])
    assert {x["name"]: x for x in only}["stuck_valve: within 2 min (runs the bound can flag half of)"]["met"]
    short = tradeoff.targets([_row("wm", "fouling", 0.9, 1.0, per_day=1.2, high=2.5, hours=150.0)], 1.0, "wm", [])
    assert [x["met"] for x in short[:3]] == [False, False, False]
    assert all(line.rstrip().endswith(("met", "MISSED")) or "bound" in line for line in tradeoff.format_targets(short))
