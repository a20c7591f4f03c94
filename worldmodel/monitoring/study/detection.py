"""Fault-detection figures of merit on reactor scenarios, as the process-monitoring literature defines them
(e.g. Chiang, Russell and Braatz, *Fault Detection and Diagnosis in Industrial Systems*, 2001; Yin et al.,
J. Process Control 22, 2012), and the comparison table (JSON + PNG).

For a detector with per-step alarm flags:

    fault detection rate (FDR)   flagged post-onset samples / post-onset samples          (pooled over runs)
    false alarm rate (FAR)       flagged normal samples / normal samples                   (fault-free runs)
    detection delay              onset to the first alarm episode that starts at or after it, minutes

An alarm episode (``episodes``) that starts before the onset is a false alarm, never a detection, even where it
lasts past the onset: a run whose only alarm began before its fault is a miss with a false alarm.
The monitor's own figures of merit in the operator's units are :mod:`worldmodel.monitoring.outcomes`'s.

Every detector's threshold is the (1 - rate) quantile of its statistic on the same normal calibration runs
(``worldmodel.monitoring.threshold``); the first ``warmup`` steps of every run are never flagged and not counted.
Ground truth: the fault events of the recordings (kind "fault": name, magnitude, onset time on the /events
channel).

The detectability bound of a fault run (``detectability``) says how much of its post-onset stretch any detector
could flag at all. It compares the run with its fault-free twin (the same run simulated without the fault: same
disturbances, same sensor noise), e_t = (reading with the fault - reading without) / noise sigma per column, and
takes at each post-onset sample t the power of the Neyman-Pearson test of "this fault" against "no fault" at
false-alarm rate alpha, for a detector that knows both noise-free trajectories and the onset:

    P_t = Phi(||e_onset..t|| - z_(1 - alpha))         ||.||: the Euclidean norm over all columns and samples

A detector that sees only the readings knows less (not the fault-free trajectory, not the disturbances), so P_t
is an upper reference for its chance of flagging t; pooled like the FDR, it is the share of post-onset samples at
which the fault has, by then, changed the readings beyond their noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import norm

from plants.files import write_atomic

from .. import episodes as E
from ..outcomes import ABRUPT, SLOW

TARGET_FDR = {**{k: 0.95 for k in ABRUPT}, **{k: 0.80 for k in SLOW}}
"""The issue's targets: detection rate >= 95 % for abrupt faults, >= 80 % for slow ones."""
@dataclass(frozen=True)
class Scenario:
    """One run's ground truth: 'normal', or a fault kind with its magnitude and onset."""

    name: str
    kind: str
    magnitude: float | None
    onset_min: float | None
    steps: int
    dt_min: float

    @property
    def normal(self) -> bool:
        return self.kind == "normal"

    @property
    def onset_step(self) -> int:
        """First sample at or after the onset (sample k is at k dt)."""
        return int(math.ceil(self.onset_min / self.dt_min - 1e-9)) if self.onset_min is not None else self.steps


def scenario_of(rec) -> Scenario:
    """The scenario of a reactor recording (``plants.recording.Recording``), from its /events channel."""
    faults = [e for e in rec.events if e.get("kind") == "fault"]
    dt = rec.sample_period_s / 60
    steps = int(min(len(c) for c in rec.channels.values() if c.role in ("observation", "action")))
    if not faults:
        return Scenario(rec.path, "normal", None, None, steps, dt)
    f = min(faults, key=lambda e: e["t_s"])
    return Scenario(rec.path, str(f["name"]), float(f["magnitude"]), float(f["t_s"]) / 60, steps, dt)


def run_metrics(flag: np.ndarray, sc: Scenario, warmup: int, merge_gap: int = 0, min_duration: int = 1) -> dict:
    """Counts of one run: normal samples and alarms before the onset, post-onset samples and alarms, the alarm
    episodes (``episodes``, of the flags after the warm-up) that start before the onset ("false_episodes"), and
    the delay: from the onset to the first episode that starts at or after it (raised min_duration - 1 steps
    after its start); an episode that starts before the onset and lasts past it is no detection."""
    steps = np.arange(len(flag))
    counted = steps >= warmup
    post = counted & (steps >= sc.onset_step)
    pre = counted & ~post
    out = {"name": sc.name, "kind": sc.kind, "magnitude": sc.magnitude, "onset_min": sc.onset_min,
           "pre_samples": int(pre.sum()), "pre_flagged": int(flag[pre].sum()),
           "post_samples": int(post.sum()), "post_flagged": int(flag[post].sum()), "delay_min": None}
    eps = E.episodes(np.asarray(flag, bool) & counted, merge_gap, min_duration)
    out["false_episodes"] = sum(a < sc.onset_step for a, _ in eps)
    hits = [a + min_duration - 1 for a, _ in eps if a >= sc.onset_step]
    if not sc.normal and hits:
        out["delay_min"] = float(max(0.0, hits[0] * sc.dt_min - sc.onset_min))
    return out


def detectability(effect: np.ndarray, sc: Scenario, warmup: int, rate: float) -> dict:
    """The bound of one fault run, as ``run_metrics`` counts: effect (T, C), the fault's effect on every reading in
    units of its noise sigma (reading minus the fault-free twin's, over sigma). post_flagged is the expected
    number of post-onset samples flagged, sum of P_t; delay_min the time from the onset until P_t reaches 1/2."""
    e = np.asarray(effect, np.float64)
    steps = np.arange(len(e))
    after = steps >= sc.onset_step
    power = norm.cdf(np.sqrt(np.cumsum(np.where(after[:, None], e, 0.0) ** 2, 0).sum(1)) - norm.ppf(1 - rate))
    post = after & (steps >= warmup)
    half = np.flatnonzero(post & (power >= 0.5))
    return {"name": sc.name, "kind": sc.kind, "magnitude": sc.magnitude, "onset_min": sc.onset_min,
            "pre_samples": 0, "pre_flagged": 0, "post_samples": int(post.sum()),
            "post_flagged": float(power[post].sum()),
            "delay_min": float(max(0.0, half[0] * sc.dt_min - sc.onset_min)) if len(half) else None}


def _ratio(a: int, b: int) -> float | None:
    return a / b if b else None


def summarise(rows: list[dict]) -> dict:
    """Pooled FDR, mean delay over detected runs, detected count, pre-onset FAR of the runs ``rows``."""
    post = sum(r["post_samples"] for r in rows)
    delays = [r["delay_min"] for r in rows if r["delay_min"] is not None]
    return {"fdr": _ratio(sum(r["post_flagged"] for r in rows), post),
            "delay_min": float(np.mean(delays)) if delays else None,
            "delay_median_min": float(np.median(delays)) if delays else None,
            "detected": len(delays), "scenarios": len(rows),
            "pre_onset_far": _ratio(sum(r["pre_flagged"] for r in rows), sum(r["pre_samples"] for r in rows))}


def table(results: dict[str, list[dict]], rate: float, bound: list[dict] | None = None) -> dict:
    """The comparison: results[detector] = run_metrics of every run (normal and faulted, same runs for all);
    bound: ``detectability`` of the fault runs (optional).

    Returns {"target_false_alarm_rate", "detectors", "false_alarm_rate" {detector: FAR on the normal runs},
    "faults" {kind: {detector: summary}}, "by_magnitude" {"kind:magnitude": {detector: summary}}, "runs"}; with
    ``bound``, also "bound" {"faults" {kind: summary}, "by_magnitude" {...}, "runs"}.
    """
    out = {"target_false_alarm_rate": rate, "detectors": list(results), "false_alarm_rate": {}, "faults": {},
           "by_magnitude": {}, "runs": results}
    if bound:
        out["bound"] = {"faults": {}, "by_magnitude": {}, "runs": bound}
        for kind in sorted({r["kind"] for r in bound}):
            these = [r for r in bound if r["kind"] == kind]
            out["bound"]["faults"][kind] = summarise(these)
            for mag in sorted({r["magnitude"] for r in these}):
                out["bound"]["by_magnitude"][f"{kind}:{mag:g}"] = summarise([r for r in these if r["magnitude"] == mag])
    for det, rows in results.items():
        normal = [r for r in rows if r["kind"] == "normal"]
        out["false_alarm_rate"][det] = _ratio(sum(r["pre_flagged"] for r in normal),
                                              sum(r["pre_samples"] for r in normal))
        kinds = sorted({r["kind"] for r in rows if r["kind"] != "normal"})
        for kind in kinds:
            these = [r for r in rows if r["kind"] == kind]
            out["faults"].setdefault(kind, {})[det] = summarise(these)
            for mag in sorted({r["magnitude"] for r in these}):
                key = f"{kind}:{mag:g}"
                out["by_magnitude"].setdefault(key, {})[det] = summarise([r for r in these if r["magnitude"] == mag])
    return out


def delay_ratio(results: dict[str, list[dict]], ours: str, reference: str, kind: str | None = None) -> dict:
    """Mean delay of ``ours`` over that of ``reference`` on the fault runs both detect (paired)."""
    a = {r["name"]: r for r in results[ours] if r["kind"] != "normal" and (kind is None or r["kind"] == kind)}
    b = {r["name"]: r for r in results[reference] if r["name"] in a}
    common = [n for n in a if a[n]["delay_min"] is not None and b[n]["delay_min"] is not None]
    if not common:
        return {"ratio": None, "runs": 0}
    da, db = np.mean([a[n]["delay_min"] for n in common]), np.mean([b[n]["delay_min"] for n in common])
    return {"ratio": float(da / db) if db > 0 else (1.0 if da == 0 else math.inf), "runs": len(common),
            "ours_min": float(da), "reference_min": float(db)}


def targets(tab: dict, ours: str, references=("pca_t2", "pca_spe")) -> dict:
    """The issue's targets for detector ``ours``: FAR <= target, FDR per fault kind >= 95 % (abrupt) or 80 %
    (slow), mean delay <= half of each reference's (paired). Each entry: value, target, met, and the shortfall."""
    rate = tab["target_false_alarm_rate"]
    far = tab["false_alarm_rate"][ours]
    out = {"false_alarm_rate": {"value": far, "target": rate, "met": far is not None and far <= rate}}
    for kind, by_det in tab["faults"].items():
        fdr = by_det[ours]["fdr"]
        goal = TARGET_FDR.get(kind)
        if goal is not None:
            out[f"fdr:{kind}"] = {"value": fdr, "target": goal, "met": fdr is not None and fdr >= goal,
                                  "short_by": None if fdr is None or fdr >= goal else goal - fdr}
            if "bound" in tab and kind in tab["bound"]["faults"]:
                out[f"fdr:{kind}"]["bound"] = tab["bound"]["faults"][kind]["fdr"]
    for ref in references:
        if ref in tab["runs"]:
            d = delay_ratio(tab["runs"], ours, ref)
            out[f"delay_vs_{ref}"] = {**d, "target": 0.5, "met": d["ratio"] is not None and d["ratio"] <= 0.5}
    return out


def format_table(tab: dict) -> str:
    """The table as text: one row per fault kind, FDR % / mean delay min per detector (and the detectability
    bound, where the table has it); then FAR per detector."""
    dets = tab["detectors"]
    bound = tab.get("bound", {}).get("faults", {})
    w = max(12, *(len(d) for d in dets))
    lines = ["fault detection rate % / mean delay min (detected/runs)" + ("; bound: detectability, % / min to 1/2"
                                                                       if bound else ""),
             f"{'fault':<16}" + "".join(f"{d:>{w + 2}}" for d in dets) + (f"{'bound':>{w + 2}}" if bound else "")]
    for kind, by in tab["faults"].items():
        cells = []
        for d in dets:
            s = by[d]
            fdr = "-" if s["fdr"] is None else f"{100 * s['fdr']:.0f}"
            delay = "-" if s["delay_min"] is None else f"{s['delay_min']:.1f}"
            cells.append(f"{fdr}/{delay} ({s['detected']}/{s['scenarios']})")
        if kind in bound:
            b = bound[kind]
            delay = "-" if b["delay_min"] is None else f"{b['delay_min']:.1f}"
            cells.append(f"{100 * b['fdr']:.0f}/{delay}")
        lines.append(f"{kind:<16}" + "".join(f"{c:>{w + 2}}" for c in cells))
    far = tab["false_alarm_rate"]
    lines.append(f"{'FAR % (normal)':<16}" + "".join(
        f"{'-' if far[d] is None else f'{100 * far[d]:.2f}':>{w + 2}}" for d in dets))
    return "\n".join(lines)


def write_png(path: Path, tab: dict, title: str = "") -> None:
    """Three panels: FDR per fault kind and detector (target lines), mean delay, FAR per detector."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dets, kinds = tab["detectors"], list(tab["faults"])
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8), gridspec_kw={"width_ratios": [3, 3, 1.4]},
                             constrained_layout=True)
    x = np.arange(len(kinds))
    width = 0.8 / max(1, len(dets))
    colors = plt.get_cmap("tab10")(np.arange(len(dets)) % 10)
    for i, d in enumerate(dets):
        fdr = [100 * (tab["faults"][k][d]["fdr"] or 0) for k in kinds]
        delay = [tab["faults"][k][d]["delay_min"] or np.nan for k in kinds]
        axes[0].bar(x + i * width - 0.4 + width / 2, fdr, width, label=d, color=colors[i])
        axes[1].bar(x + i * width - 0.4 + width / 2, delay, width, label=d, color=colors[i])
    bound = tab.get("bound", {}).get("faults", {})
    for j, k in enumerate(kinds):
        if k in TARGET_FDR:
            axes[0].hlines(100 * TARGET_FDR[k], j - 0.45, j + 0.45, colors="k", linestyles="--", lw=1)
        if k in bound:
            axes[0].hlines(100 * bound[k]["fdr"], j - 0.45, j + 0.45, colors="k", lw=2.5,
                           label="detectability bound" if j == 0 else None)
    axes[0].set_title("dashed: target" + ("; solid: detectability bound" if bound else ""), fontsize=9)
    for ax, label in ((axes[0], "fault detection rate, %"),
                      (axes[1], "mean detection delay, min (detected runs)")):
        ax.set_xticks(x, [k.replace("_", "\n") for k in kinds], fontsize=8)
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylim(0, 105)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncol=len(dets), fontsize=8)
    far = [100 * (tab["false_alarm_rate"][d] or 0) for d in dets]
    axes[2].bar(np.arange(len(dets)), far, color=colors)
    axes[2].axhline(100 * tab["target_false_alarm_rate"], color="k", ls="--", lw=1)
    axes[2].set_xticks(np.arange(len(dets)), dets, rotation=60, ha="right", fontsize=7)
    axes[2].set_ylabel("false alarm rate on normal runs, % (dashed: target)")
    if title:
        fig.suptitle(title, fontsize=10)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, lambda p: fig.savefig(p, dpi=110, format="png"))
    plt.close(fig)
