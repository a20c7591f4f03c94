"""benchmarks/bench_accuracy.py's verdicts: the targets it prints pass and fail where they should."""

import importlib.util
from pathlib import Path

import numpy as np

PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_accuracy.py"
spec = importlib.util.spec_from_file_location("bench_accuracy", PATH)
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)
H = bench.HORIZON


def _seed(model_t, model_noise, cov=0.9, step=(1.0, 1.0)):
    flat = lambda v: [float(v)] * H  # noqa: E731
    nmse = {"persistence": {"T": flat(0.01), "flow": flat(1.5)}, "arx(2,2)": {"T": flat(0.02), "flow": flat(0.8)},
            "model": {"T": list(model_t), "flow": flat(model_noise)}}
    mean = {m: list(np.mean([v["T"], v["flow"]], 0)) for m, v in nmse.items()}
    return {"readings": ["T", "flow"], "nmse": nmse, "mean": mean,
            "coverage_90": {"T": flat(cov), "flow": flat(cov)},
            "step_change": {"T": list(step), "flow": [1.0, None]}}


def test_beats_every_horizon_with_slack_only_for_unpredictable_readings():
    suite = {"first": 1}
    lines, ok = bench.targets(suite, [_seed([0.009] * H, 0.83), _seed([0.0095] * H, 0.83)])
    assert ok, lines  # T below persistence everywhere; flow within 5 % of ARX's 0.8 (best baseline >= 0.5)
    worse_once = [0.009] * H
    worse_once[0] = 0.02
    lines, ok = bench.targets(suite, [_seed(worse_once, 0.83)])
    assert not ok and any("T: FAIL at 1 of 50 horizons (first h1" in line for line in lines), lines
    lines, ok = bench.targets(suite, [_seed([0.009] * H, 0.9)])  # 12 % above ARX: beyond the slack
    assert not ok and any("flow: FAIL" in line for line in lines)
    # dm_control scores from horizon 5: a miss before it does not count
    assert bench.targets({"first": 5}, [_seed(worse_once, 0.83)])[1]


def test_calibration_and_plausibility_verdicts():
    suite = {"first": 1}
    assert not bench.targets(suite, [_seed([0.009] * H, 0.83, cov=0.7)])[1]
    lines, ok = bench.targets(suite, [_seed([0.009] * H, 0.83, step=(2.0, 1.0))])
    assert not ok and any("plausibility, T: FAIL" in line and "2.00 x" in line for line in lines)
    assert not any("plausibility, flow" in line for line in lines)  # no noise-free truth: not scored


def test_fresh_campaign_is_scored_beside_the_targets_but_not_counted():
    suite = {"first": 1}
    good, worse_once = _seed([0.009] * H, 0.83), [0.009] * H
    worse_once[9] = 0.02
    fresh = _seed(worse_once, 0.83, cov=0.97)
    good["fresh"] = {"runs": 48, "windows": 192, "nmse": fresh["nmse"], "coverage_90": fresh["coverage_90"]}
    lines, ok = bench.targets(suite, [good])
    assert ok, lines  # the held-out split decides the verdict
    assert any(line.startswith("(not a target) on a fresh campaign (48 runs, 192 windows), beats best baseline, T: "
                               "FAIL at 1 horizons (first h10") for line in lines), lines
    assert any("fresh campaign" in line and "calibration 90 %, T: FAIL (h1/10/50: 0.97/0.97/0.97)" in line
               for line in lines), lines
