"""``tradeoff.targets`` with a margin: thresholds calibrated below the goal, the held-out rate judged against the goal."""

from worldmodel.monitoring.study import tradeoff


def _row(budget, per_day, high, kind=None, within=None, delay=None, detector="wm"):
    return {"detector": detector, "budget_per_day": budget, "kind": kind, "heldout_per_day": per_day,
            "heldout_ci_high": high, "heldout_hours": 250.0, "within_deadline": within, "median_delay_s": delay,
            "deadline_s": 120.0, "runs": 8, "detected": 8, "saturated": False}


def test_a_margin_is_judged_against_the_goal_not_the_budget_it_calibrated_at():
    rows = []
    for det, delay in (("wm", 30.0), ("pca", 100.0)):
        for b, per_day, high in ((0.48, 0.7, 1.6), (1.0, 1.3, 2.4)):
            rows += [_row(b, per_day, high, detector=det),
                     _row(b, per_day, high, "sensor_bias", 0.97, delay, detector=det)]
    plain = {t["name"]: t for t in tradeoff.targets(rows, 1.0, "wm", ["pca"])}
    assert not plain["false alarms / day"]["met"] and not plain["false alarms / day, upper 95 %"]["met"]
    margin = {t["name"]: t for t in tradeoff.targets(rows, 0.48, "wm", ["pca"], goal=1.0)}
    assert margin["false alarms / day"]["value"] == 0.7 and margin["false alarms / day"]["met"]
    assert margin["false alarms / day"]["target"] == "<= 1" and margin["false alarms / day, upper 95 %"]["met"]
    strict = {t["name"]: t for t in tradeoff.targets(rows, 0.48, "wm", ["pca"])}  # judged at its own budget
    assert not strict["false alarms / day"]["met"]


def test_the_delay_is_also_compared_with_the_best_detector_that_learns_from_data_alone():
    rows = []
    for det, delay in (("wm", 30.0), ("ekf", 20.0), ("pca", 100.0)):
        rows += [_row(1.0, 0.5, 1.2, detector=det), _row(1.0, 0.5, 1.2, "sensor_bias", 0.97, delay, detector=det)]
    got = {t["name"]: t for t in tradeoff.targets(rows, 1.0, "wm", ["ekf", "pca"], data_driven=["pca"])}
    physics = got["sensor_bias: median delay / best classical's"]
    data = got["sensor_bias: median delay / best data-driven classical's"]
    assert physics["reference"] == "ekf" and physics["value"] == 1.5 and not physics["met"]
    assert data["reference"] == "pca" and data["value"] == 0.3 and data["met"]


def test_rows_the_bound_misses_are_scored_against_it():
    rows = []
    for det, within, delay in (("wm", 0.75, 50.0), ("ekf", 0.62, 48.0), ("pca", 0.1, None)):
        rows += [_row(1.0, 0.5, 1.2, detector=det), _row(1.0, 0.5, 1.2, "stuck_valve", within, delay, detector=det),
                 _row(1.0, 0.5, 1.2, "sensor_bias", 1.0, {"wm": 6.0, "ekf": 36.0, "pca": None}[det], detector=det)]
    got = {t["name"]: t for t in tradeoff.targets(rows, 1.0, "wm", ["ekf", "pca"], anchor="ekf")}
    assert not got["stuck_valve: within 2 min"]["met"]  # 0.75 against 0.95
    against = got["stuck_valve: within 2 min, against ekf (it misses 0.95)"]
    assert against["met"] and against["target"] == ">= 0.62"
    assert "sensor_bias: within 2 min, against ekf (it misses 0.95)" not in got  # the EKF meets that row
    slow = got["stuck_valve: median delay / ekf's (the bound)"]
    assert not slow["met"] and abs(slow["value"] - 50 / 48) < 1e-9
    assert got["sensor_bias: median delay / ekf's (the bound)"]["met"]
    assert "stuck_valve: median delay / ekf's (the bound)" not in {
        t["name"] for t in tradeoff.targets(rows, 1.0, "wm", ["ekf", "pca"])}  # no anchor, no such rows
