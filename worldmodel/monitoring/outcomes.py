"""Each monitored run's alarms judged against its recorded fault, in the operator's units and on any plant's clock
(seconds): ``worldmodel monitor``'s verdicts (alarms.json's "scoring") and the fault-detection study's.

``score_episodes`` judges one run: an alarm episode that starts before the fault's onset is a false alarm, never a
detection, even where it lasts past the onset; the delay runs from the onset to the raise of the first episode
that starts at or after it. ``summarise_episodes`` gives per fault kind and magnitude the share of runs detected
within a deadline, the median and 90th-percentile delay (over all runs, a miss counting as infinitely late: None
where more than half, or a tenth, are missed); per hour of normal operation (fault-free runs, and fault runs
before their onset, after the warm-up) the false alarm episodes, with their 95 % (Garwood) interval.
"""

from __future__ import annotations

import math

import numpy as np

from . import episodes as E

ABRUPT = ("cooling_failure", "sensor_bias", "stuck_valve")
SLOW = ("catalyst_decay", "fouling", "sensor_drift")
"""The reactor's fault kinds, abrupt and slow: they set the deadlines below and the order of the tables."""
DEADLINE_S = {"cooling_failure": 120.0, "sensor_bias": 120.0, "stuck_valve": 120.0,
              **{k: 1200.0 for k in SLOW}}
"""Detection deadlines, seconds after the onset: 2 minutes for abrupt reactor faults, 20 for slow ones."""


def score_episodes(name: str, kind: str, magnitude: float | None, onset_s: float | None, t_s: np.ndarray,
                   sample_period_s: float, alarms: list[dict], warmup: int) -> dict:
    """One monitored run judged honestly: alarms (``score.alarms``: "start_step", "start_s", "raised_s") on the
    run's clock t_s (T,) seconds, its fault (kind, magnitude, onset_s; kind "normal" and onset None without).

    Returns {"name", "kind", "magnitude", "onset_s", "normal_hours" (after the warm-up, up to the onset),
    "false_alarms_s" [start of every episode that starts before the onset], "delay_s" (raised time of the first
    episode that starts at or after the onset, minus the onset; None: missed or no fault), "verdict"}."""
    t = np.asarray(t_s, np.float64)
    start = t[warmup] if len(t) > warmup else (t[-1] + sample_period_s if len(t) else 0.0)
    end = (t[-1] + sample_period_s) if len(t) else 0.0
    normal_end = end if onset_s is None else min(end, max(start, onset_s))
    false = [float(a["start_s"]) for a in alarms if onset_s is None or a["start_s"] < onset_s]
    hits = [a for a in alarms if onset_s is not None and a["start_s"] >= onset_s]
    delay = None if not hits else float(max(0.0, hits[0]["raised_s"] - onset_s))
    verdict = ("no fault" if onset_s is None else "missed" if delay is None else "detected")
    return {"name": name, "kind": kind, "magnitude": magnitude, "onset_s": onset_s,
            "normal_hours": max(0.0, normal_end - start) / 3600.0, "false_alarms_s": false, "delay_s": delay,
            "verdict": verdict}


def _percentile(delays: list[float | None], q: float) -> float | None:
    """The q-th percentile of delays, a miss (None) infinitely late; None where it falls on a miss."""
    if not delays:
        return None
    x = np.sort([math.inf if d is None else d for d in delays])
    v = float(x[min(len(x) - 1, max(0, math.ceil(q / 100 * len(x)) - 1))])  # the smallest d with q % at or below
    return v if math.isfinite(v) else None


def summarise_episodes(rows: list[dict], deadlines: dict[str, float] | None = None) -> dict:
    """The figures of merit of runs judged by ``score_episodes``: {"false_alarms" (episodes per hour of normal
    operation: ``episodes.rate_summary``), "faults" {"kind" or "kind:magnitude": {"runs", "detected",
    "deadline_s", "within_deadline" (share of runs), "median_delay_s", "p90_delay_s"}}}; deadlines: seconds per
    fault kind (default ``DEADLINE_S``; a kind without one: detection at any time)."""
    deadlines = DEADLINE_S if deadlines is None else deadlines
    count = sum(len(r["false_alarms_s"]) for r in rows)
    out = {"false_alarms": E.rate_summary(count, sum(r["normal_hours"] for r in rows)), "faults": {}}
    faulted = [r for r in rows if r["onset_s"] is not None]
    groups: dict[str, list[dict]] = {}
    for r in faulted:
        groups.setdefault(r["kind"], []).append(r)
        if r["magnitude"] is not None:
            groups.setdefault(f"{r['kind']}:{r['magnitude']:g}", []).append(r)
    for key, these in sorted(groups.items()):
        limit = deadlines.get(key.split(":")[0], math.inf)
        delays = [r["delay_s"] for r in these]
        out["faults"][key] = {
            "runs": len(these), "detected": sum(d is not None for d in delays),
            "deadline_s": None if math.isinf(limit) else limit,
            "within_deadline": sum(d is not None and d <= limit for d in delays) / len(these),
            "median_delay_s": _percentile(delays, 50), "p90_delay_s": _percentile(delays, 90)}
    return out


def judge_run(run, warmup: int) -> dict:
    """A monitored run (:class:`.stream.RunMonitor`) judged by its ground truth (``score_episodes``): its first
    fault event, if any."""
    s = run.summary()
    faults = sorted((g for g in s["ground_truth"] if g.get("kind") == "fault"), key=lambda g: g["t_s"])
    f = faults[0] if faults else None
    mag = None if f is None or f.get("magnitude") is None else float(f["magnitude"])
    return score_episodes(s["name"], "normal" if f is None else str(f.get("name")), mag,
                          None if f is None else float(f["t_s"]), run.series("t_s"), run.dt_s, s["alarms"], warmup)
