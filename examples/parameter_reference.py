"""The parameter reference of a fault-detection campaign: how much of catalyst decay and fouling a detector could
flag that reads the plant's true catalyst activity and heat transfer, at the same false-alarm rate.

    python examples/parameter_reference.py OUT [--false-alarm-rate 0.01] [--warmup 30] [--persist 1 5 10 20]
                                           [--results [FILE]]   (the table into docs/results.md)

OUT is a folder of ``examples/fault_detection.py``. Both faults act through a multiplier that every reactor
recording holds as ground truth in /cstr/state: catalyst_decay through k_factor (k0's), fouling through UA_factor.
Normal runs move them too: deactivation spikes take 9-30 % off k0 and recover within a minute or two; mixing
bursts raise UA. For each persistence window m the statistic is the multiplier's deficit 1 - factor, its minimum
over the last m samples (a deficit that has lasted m samples); the threshold is its (1 - rate) quantile over the
normal runs (OUT/normal and OUT/normal-calibration, warm-up left out), and the detection rate and delay are those
of ``fault_detection.py`` on the fault runs of OUT/faults.

Where the detectability bound (fault run against its fault-free twin) says what the readings change beyond their
noise, this says what a detector could do that knew the fault's own parameter exactly but not which of its
changes are faults: an upper reference that counts the normal disturbances that look like the fault. Writes
OUT/parameter_reference.json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from plants.files import write_json
from plants.recording import RecordingError, read
from worldmodel.monitoring.study import detection
from worldmodel.monitoring.episodes import flagged
from worldmodel.monitoring.threshold import threshold

FACTORS = {"catalyst_decay": "k_factor", "fouling": "UA_factor"}
"""Fault kind -> the /cstr/state field it scales."""


def persistent_deficit(factor: np.ndarray, m: int) -> np.ndarray:
    """(T,) min over samples t - m + 1 .. t of 1 - factor (fewer at the start of the run)."""
    deficit = 1.0 - np.asarray(factor, np.float64)
    padded = np.r_[np.full(m - 1, np.inf), deficit]
    return np.lib.stride_tricks.sliding_window_view(padded, m).min(1)


def reference(normal: list[np.ndarray], faults: list[tuple[detection.Scenario, np.ndarray]], m: int, rate: float,
              warmup: int) -> dict:
    """{"threshold", "fdr", "delay_min", "detected", "scenarios", "by_magnitude" {magnitude: fdr}} of the
    persistent deficit over windows of m samples; normal: factors of normal runs [(T,)], faults: (scenario,
    factor) of fault runs."""
    thr = threshold([persistent_deficit(x, m) for x in normal], rate, warmup)
    rows = [detection.run_metrics(flagged(persistent_deficit(x, m), thr, warmup), sc, warmup)
            for sc, x in faults]
    out = {"threshold": thr, **detection.summarise(rows)}
    out["by_magnitude"] = {str(mag): detection.summarise([r for r in rows if r["magnitude"] == mag])["fdr"]
                           for mag in sorted({r["magnitude"] for r in rows})}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="a folder of examples/fault_detection.py")
    ap.add_argument("--false-alarm-rate", type=float, default=0.01)
    ap.add_argument("--warmup", type=int, default=30, help="steps at each run's start never flagged (30)")
    ap.add_argument("--persist", type=int, nargs="+", default=[1, 5, 10, 20],
                    help="persistence windows m, samples (1 5 10 20)")
    from worldmodel.results import add_flag, code, write_section

    add_flag(ap)
    args = ap.parse_args()
    if not 0 < args.false_alarm_rate < 1 or args.warmup < 0 or min(args.persist) < 1:
        ap.error("--false-alarm-rate must be within (0, 1), --warmup >= 0, every --persist >= 1")
    try:
        normal_paths = sorted((args.out / "normal").glob("*.mcap")) + sorted(
            (args.out / "normal-calibration").glob("*.mcap"))
        fault_paths = sorted((args.out / "faults").glob("*.mcap"))
        if not normal_paths or not fault_paths:
            raise ValueError(f"{args.out}: no normal/*.mcap or faults/*.mcap (a folder of fault_detection.py?)")
        states = [read(p).channel("/cstr/state").data for p in normal_paths]
        faulted = [(detection.scenario_of(rec), rec.channel("/cstr/state").data) for rec in map(read, fault_paths)]
    except (OSError, ValueError, KeyError, RecordingError) as exc:
        print(f"parameter_reference: error: {exc}", file=sys.stderr)
        return 1
    report = {"false_alarm_rate": args.false_alarm_rate, "warmup": args.warmup, "normal_runs": len(states),
              "faults": {}}
    lines = [f"parameter reference: {len(states)} normal runs, false-alarm rate {args.false_alarm_rate:.2%}"]
    print(lines[0])
    for kind, field in FACTORS.items():
        runs = [(sc, st[field]) for sc, st in faulted if sc.kind == kind]
        if not runs:
            continue
        report["faults"][kind] = {"factor": field, "by_persistence": {}}
        for m in args.persist:
            ref = reference([st[field] for st in states], runs, m, args.false_alarm_rate, args.warmup)
            report["faults"][kind]["by_persistence"][str(m)] = ref
            mags = "  ".join(f"{k}: {v:.0%}" for k, v in ref["by_magnitude"].items())
            delay = "-" if ref["delay_min"] is None else f"{ref['delay_min']:.1f} min"
            lines.append(f"  {kind:<15} m={m:<3} deficit > {ref['threshold']:.3f}: detection {ref['fdr']:.0%}, "
                         f"delay {delay} ({ref['detected']}/{ref['scenarios']})  by magnitude {mags}")
            print(lines[-1])
    write_json(args.out / "parameter_reference.json", report)
    print(f"wrote {args.out / 'parameter_reference.json'}")
    if args.results:
        body = f"On the fault-detection campaign in `{args.out}`.\n\n" + code("\n".join(lines))
        print(f"wrote section parameter-reference of {write_section('parameter-reference', body, args.results)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
