"""The trade-off between false alarms and detection, the ARL curve of process control, for detectors whose alarms
are statistics over thresholds (the world model's monitor, PCA T^2 and SPE, dynamic PCA).

For every false-alarm budget R (alarm episodes per day of normal operation) every detector's thresholds are
calibrated on the same normal runs to R, as the monitor calibrates its own (``tail.calibrate_tail``: each
statistic's threshold from the exponential tail of its hourly maxima, a d-th of the budget each, where the budget
is too small to be counted; else ``episodes.calibrate_level``, with the same episodes, merge gap and minimum
duration, hours on the recording's clock). A detector is one or more statistics (the monitor: its smoothed score,
its shift statistic, each CUSUM feature); a step is flagged where any is over its threshold. The fault runs and
the held-out normal runs are then judged honestly (``outcomes.score_episodes``: an episode that starts before
the onset is a false alarm; ``summarise_episodes``): per fault kind the share of runs detected within the kind's
deadline and the median delay (a miss counting as infinitely late), and per day of held-out normal operation
(fault-free runs, and fault runs before their onset) the false alarm episodes with their 95 % interval.

A point rests on too little normal operation ("enough" false) where the upper bound of its rate's interval is
over twice the budget (``episodes.enough_data``), on the calibration runs or on the held-out ones. A detector
calibrated by counting is *saturated* at a budget where its calibration runs' episodes (plus one) stay under half of
it at every threshold: lower thresholds merge its alarms into fewer, longer episodes (at the lowest, one per run),
so it cannot alarm that often as separate episodes; such points are marked and left out of the picture.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plants.files import write_atomic, write_text_atomic

from .. import episodes as E
from .. import outcomes as O
from .. import tail as Tail
from . import detection as D

BUDGETS = (0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0)
"""False alarm episodes per day, log-spaced."""

COLUMNS = ("detector", "budget_per_day", "cal_hours", "cal_episodes", "cal_per_day", "cal_enough", "saturated",
           "thresholds",
           "heldout_hours", "heldout_episodes", "heldout_per_day", "heldout_ci_low", "heldout_ci_high",
           "heldout_enough", "kind", "runs", "detected", "deadline_s", "within_deadline", "median_delay_s",
           "p90_delay_s")
"""The table's columns: one row per detector, budget and fault kind."""


@dataclass
class Run:
    """One judged run: its fault (kind "normal", onset None without), its clock t_s (T,) seconds, and per detector
    its statistics [(T,)], in the order of that detector's calibration statistics."""

    name: str
    kind: str
    magnitude: float | None
    onset_s: float | None
    t_s: np.ndarray
    sample_period_s: float
    stats: dict[str, list[np.ndarray]]


def calibrate_detectors(cal_stats: dict[str, list[list[np.ndarray]]], hours: float, budgets, warmup: int,
                        merge_gap: int, min_duration: int = 1) -> dict[str, list[dict]]:
    """Per detector, per budget, ``tail.calibrate_tail`` on the calibration runs (as the monitor calibrates):
    cal_stats[detector] is per statistic the values of every calibration run [(T_i,)]; hours: their normal
    operation after the warm-up."""
    return {det: [Tail.calibrate_tail(stats, hours, r, warmup, merge_gap, min_duration) for r in budgets]
            for det, stats in cal_stats.items()}


def alarms(flag: np.ndarray, t_s: np.ndarray, merge_gap: int, min_duration: int = 1) -> list[dict]:
    """The alarm episodes of flags (T,) on the clock t_s (T,): {"start_step", "start_s", "raised_s"}."""
    return [{"start_step": a, "start_s": float(t_s[a]), "raised_s": float(t_s[a + min_duration - 1])}
            for a, _ in E.episodes(flag, merge_gap, min_duration)]


def judge(runs: list[Run], cals: dict[str, list[dict]], budgets, warmup: int, merge_gap: int,
          min_duration: int = 1, deadlines: dict[str, float] | None = None, by_magnitude: bool = False) -> list[dict]:
    """The table (``COLUMNS``): every detector of ``cals`` (``calibrate_detectors``) at every budget on the judged
    runs; per fault kind, or with ``by_magnitude`` per "kind:magnitude"."""
    rows = []
    for det, per_budget in cals.items():
        for r, cal in zip(budgets, per_budget):
            scored = [O.score_episodes(run.name, run.kind, run.magnitude, run.onset_s, run.t_s, run.sample_period_s,
                                       alarms(E.flagged_any(run.stats[det], cal["thresholds"], warmup), run.t_s,
                                              merge_gap, min_duration), warmup) for run in runs]
            summary = O.summarise_episodes(scored, deadlines)
            fa = summary["false_alarms"]
            head = {"detector": det, "budget_per_day": float(r), "cal_hours": cal["hours"],
                    "cal_episodes": cal["episodes"], "cal_per_day": cal["per_day"], "cal_enough": cal["enough"],
                    "saturated": cal.get("method", "count") == "count"
                    and cal["episodes"] + 1 <= 0.5 * r * cal["hours"] / 24,
                    "thresholds": [float(t) for t in cal["thresholds"]],
                    "heldout_hours": fa["hours"], "heldout_episodes": fa["episodes"], "heldout_per_day": fa["per_day"],
                    "heldout_ci_low": fa["per_day_ci"][0], "heldout_ci_high": fa["per_day_ci"][1],
                    "heldout_enough": fa["hours"] > 0 and E.enough_data(fa["episodes"], fa["hours"], r)}
            for kind, f in summary["faults"].items():
                if (":" in kind) == by_magnitude:
                    rows.append({**head, "kind": kind, "runs": f["runs"], "detected": f["detected"],
                                 "deadline_s": f["deadline_s"], "within_deadline": f["within_deadline"],
                                 "median_delay_s": f["median_delay_s"], "p90_delay_s": f["p90_delay_s"]})
    return rows


def kinds_of(rows: list[dict]) -> list[str]:
    """The fault kinds of the table, abrupt ones first (``outcomes.ABRUPT``, ``SLOW``), in first-seen order."""
    seen = list(dict.fromkeys(r["kind"] for r in rows))
    order = {k: i for i, k in enumerate(O.ABRUPT + O.SLOW)}
    return sorted(seen, key=lambda k: order.get(k, len(order)))


def best(rows: list[dict], budget: float, kind: str, among: list[str]) -> dict | None:
    """The row of the detector among ``among`` that does best on ``kind`` at ``budget``: the highest share within
    the deadline, then the shortest median delay (a miss: infinitely late)."""
    cands = [r for r in rows if r["detector"] in among and r["kind"] == kind and r["budget_per_day"] == budget
             and not r["saturated"]]
    key = lambda r: (-r["within_deadline"], math.inf if r["median_delay_s"] is None else r["median_delay_s"])  # noqa
    return min(cands, key=key) if cands else None


def budget_rate(budget_per_day: float, sample_period_s: float) -> float:
    """The per-sample false-alarm rate of a detector whose every flagged sample is an episode of its own, at a
    budget of alarm episodes per day: the budget spread over a day's samples (the rate at which
    ``detection.detectability`` is compared with detectors calibrated to that budget; an approximation, since a
    detector's flagged samples come in episodes)."""
    return budget_per_day * sample_period_s / 86400.0


def _row(rows: list[dict], detector: str, budget: float, kind: str | None = None) -> dict | None:
    """The row of ``detector`` at ``budget`` for ``kind`` (None: its first row there)."""
    return next((r for r in rows if r["detector"] == detector and r["budget_per_day"] == budget
                 and kind in (None, r["kind"])), None)


def targets(rows: list[dict], budget: float, detector: str, among: list[str], min_hours: float = 200.0,
            detectable: list[dict] | None = None, reachable: dict[str, float] | None = None,
            goal: float | None = None, data_driven: list[str] | None = None,
            anchor: str | None = None) -> list[dict]:
    """The targets at one budget for ``detector``: on at least ``min_hours`` of held-out normal operation at most
    ``budget`` false alarm episodes a day, the upper 95 % bound at most twice that; per fault kind a share within
    the deadline of at least ``detection.TARGET_FDR`` (the stuck valve's over the rows ``detectable``: ``judge`` on
    its runs whose detectability bound can flag at least half their post-onset samples); a median delay at most
    half the best of ``among``'s (met where that best misses more than half and ``detector`` does not).
    ``reachable``: per kind, the share of runs whose detectability bound reaches 1/2 within the deadline. goal:
    the false alarms a day the held-out rate is judged against, where the thresholds were calibrated below it at
    ``budget`` (a margin, ``episodes.margin_rate``); None: the budget itself. data_driven: the detectors of
    ``among`` that learn from data alone (not the plant's equations): the median delay is also compared with the
    best of them (a reference row, "met" as the other). anchor: the causal detectability bound among ``among``
    (the EKF on the plant's equations); where it misses a share row itself, that row is also scored against it
    (at least its share); and since it cannot be half as fast as the best classical detector when it is one of
    them, every kind's median delay is also scored against it (at most its own).

    Returns [{"name", "value", "target", "met", "bound"}] (bound: the ``reachable`` share, or None; a delay target
    also has "reference", the best classical detector)."""
    r0 = _row(rows, detector, budget)
    reachable = reachable or {}
    fa_goal = budget if goal is None else goal
    per_day, high, hours = r0["heldout_per_day"], r0["heldout_ci_high"], r0["heldout_hours"]
    out = [{"name": "held-out normal hours", "value": hours, "target": f">= {min_hours:g}",
            "met": hours >= min_hours, "bound": None},
           {"name": "false alarms / day", "value": per_day, "target": f"<= {fa_goal:g}",
            "met": per_day is not None and per_day <= fa_goal, "bound": None},
           {"name": "false alarms / day, upper 95 %", "value": high, "target": f"<= {2 * fa_goal:g}",
            "met": high is not None and high <= 2 * fa_goal, "bound": None}]
    for kind in kinds_of(rows):
        goal, row = D.TARGET_FDR.get(kind), _row(rows, detector, budget, kind)
        if goal is None or row is None:
            continue
        name = f"{kind}: within {_deadline(rows, kind)}"
        if kind == "stuck_valve" and detectable is not None:
            row = _row(detectable, detector, budget, kind)
            name += " (runs the bound can flag half of)"
        share = None if row is None else row["within_deadline"]
        out.append({"name": name, "value": share, "target": f">= {goal:g}", "met": share is None or share >= goal,
                    "bound": reachable.get(kind)})
        theirs_row = None if anchor is None else _row(detectable if kind == "stuck_valve" and detectable is not None
                                                      else rows, anchor, budget, kind)
        if theirs_row is not None and theirs_row["within_deadline"] < goal:
            bound_share = theirs_row["within_deadline"]
            out.append({"name": f"{name}, against {anchor} (it misses {goal:g})", "value": share,
                        "target": f">= {bound_share:.3g}", "met": share is not None and share >= bound_share,
                        "bound": None, "reference": anchor})
        mine = _row(rows, detector, budget, kind)["median_delay_s"]
        for label, group in (("classical", among), ("data-driven classical", data_driven)):
            if group is None:
                continue
            ref = best(rows, budget, kind, group)
            theirs = None if ref is None else ref["median_delay_s"]
            ratio = None if mine is None or theirs is None else mine / max(theirs, 1e-9)
            met = mine is not None and (theirs is None or ratio <= 0.5)
            out.append({"name": f"{kind}: median delay / best {label}'s", "value": ratio, "target": "<= 0.5",
                        "met": met, "bound": None, "reference": None if ref is None else ref["detector"]})
        if theirs_row is not None:
            theirs = _row(rows, anchor, budget, kind)["median_delay_s"]
            ratio = None if mine is None or theirs is None else mine / max(theirs, 1e-9)
            out.append({"name": f"{kind}: median delay / {anchor}'s (the bound)", "value": ratio, "target": "<= 1",
                        "met": mine is not None and (theirs is None or ratio <= 1.0), "bound": None,
                        "reference": anchor})
    return out


def format_targets(targets_: list[dict]) -> list[str]:
    """One line per target: name, value, target, met or MISSED (and the detectability bound's share)."""
    out, w = [], max((len(t["name"]) for t in targets_), default=0)
    for t in targets_:
        v = "-" if t["value"] is None else f"{t['value']:.3g}"
        beside = "" if t["bound"] is None else f"  (bound: {t['bound']:.2f} of runs)"
        beside += f"  ({t['reference']})" if t.get("reference") else ""
        out.append(f"  {t['name']:<{w}} {v:>7}  target {t['target']:<7} {'met' if t['met'] else 'MISSED'}{beside}")
    return out


def to_csv(rows: list[dict]) -> str:
    """The table as CSV (``COLUMNS``; thresholds joined by ';', None as empty)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow(["" if r[c] is None else ";".join(f"{t:.6g}" for t in r[c]) if c == "thresholds"
                    else f"{r[c]:.6g}" if isinstance(r[c], float) else r[c] for c in COLUMNS])
    return buf.getvalue()


def write_csv(path: Path, rows: list[dict]) -> None:
    write_text_atomic(Path(path), to_csv(rows))


def _cell(r: dict | None) -> str:
    """'share % / median delay min' of a row; 'saturated' where there is none (``best`` leaves those out)."""
    if r is None:
        return "saturated"
    delay = "-" if r["median_delay_s"] is None else f"{r['median_delay_s'] / 60:.1f}"
    return f"{100 * r['within_deadline']:.0f} / {delay}"


def markdown(rows: list[dict]) -> str:
    """One line per detector and budget: the held-out false alarms per day [95 % interval] and hours, then per
    fault kind the share detected within the deadline, % / median delay, min; '*' marks a rate whose interval's
    upper bound is over twice the budget (calibration or held-out); "saturated": the detector cannot reach the
    budget."""
    kinds = kinds_of(rows)
    head = ["detector", "budget /day", "calibration h", "held-out /day [95 %]"] + [
        f"{k} ({_deadline(rows, k)})" for k in kinds]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    keys = list(dict.fromkeys((r["detector"], r["budget_per_day"]) for r in rows))
    for det, b in keys:
        these = {r["kind"]: r for r in rows if r["detector"] == det and r["budget_per_day"] == b}
        r0 = next(iter(these.values()))
        held = "-" if r0["heldout_per_day"] is None else \
            f"{r0['heldout_per_day']:.2g} [{r0['heldout_ci_low']:.2g}, {r0['heldout_ci_high']:.2g}]"
        cal = f"{r0['cal_hours']:.0f}{'' if r0['cal_enough'] else '*'}" + (" (saturated)" if r0["saturated"] else "")
        held += "" if r0["heldout_enough"] else "*"
        out.append("| " + " | ".join([det, f"{b:g}", cal, held] + [_cell(these[k]) if k in these else "-"
                                                                    for k in kinds]) + " |")
    return "\n".join(out)


def _deadline(rows: list[dict], kind: str) -> str:
    d = next((r["deadline_s"] for r in rows if r["kind"] == kind), None)
    return "any time" if d is None else f"{d / 60:g} min"


def write_png(path: Path, rows: list[dict], title: str = "") -> None:
    """Per fault kind, two panels against the budget (false alarm episodes per day, log axis): the median delay
    (top, minutes, log axis; none where more than half are missed) and the share detected within the deadline
    (bottom); one curve per detector, hollow markers where the rate rests on too little normal operation. The
    last column: the held-out false alarms per day against the budget, with their 95 % intervals (a triangle at
    the upper bound where there were none)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from matplotlib.ticker import NullFormatter, ScalarFormatter

    kinds, dets = kinds_of(rows), list(dict.fromkeys(r["detector"] for r in rows))
    budgets = sorted({r["budget_per_day"] for r in rows})
    fig, axes = plt.subplots(2, len(kinds) + 1, figsize=(3.3 * (len(kinds) + 1), 6.6), squeeze=False,
                             constrained_layout=True)
    colors = plt.get_cmap("tab10")(np.arange(len(dets)) % 10)
    for i, det in enumerate(dets):
        mine = [r for r in rows if r["detector"] == det]
        for j, kind in enumerate(kinds):
            these = sorted((r for r in mine if r["kind"] == kind and not r["saturated"]),
                           key=lambda r: r["budget_per_day"])
            x = np.array([r["budget_per_day"] for r in these])
            ok = np.array([bool(r["cal_enough"] and r["heldout_enough"]) for r in these], bool)
            delay = np.array([np.nan if r["median_delay_s"] is None else max(r["median_delay_s"], 1.0) / 60
                              for r in these])
            share = np.array([100 * r["within_deadline"] for r in these])
            for ax, y in ((axes[0, j], delay), (axes[1, j], share)):
                ax.plot(x, y, "-", color=colors[i], lw=1.5, label=det if j == 0 and ax is axes[0, 0] else None)
                ax.plot(x[ok], y[ok], "o", color=colors[i], ms=5)
                ax.plot(x[~ok], y[~ok], "o", mfc="none", color=colors[i], ms=5)
        per_budget = sorted({r["budget_per_day"]: r for r in mine if not r["saturated"]}.values(),
                            key=lambda r: r["budget_per_day"])
        x = np.array([r["budget_per_day"] for r in per_budget])
        y = np.array([np.nan if r["heldout_per_day"] is None else r["heldout_per_day"] for r in per_budget])
        lo = np.array([r["heldout_ci_low"] for r in per_budget])
        hi = np.array([r["heldout_ci_high"] for r in per_budget])
        shift = 1 + 0.06 * (i - (len(dets) - 1) / 2)  # side by side
        seen = np.isfinite(y) & (y > 0)
        axes[0, -1].vlines(x[np.isfinite(y)] * shift, np.maximum(lo, 1e-2)[np.isfinite(y)], hi[np.isfinite(y)],
                           color=colors[i], lw=1)
        axes[0, -1].plot(x[seen] * shift, y[seen], "o", color=colors[i], ms=4)
        axes[0, -1].plot(x[~seen & np.isfinite(y)] * shift, hi[~seen & np.isfinite(y)], "v", color=colors[i], ms=4)
    for j, kind in enumerate(kinds):
        axes[0, j].set_title(f"{kind} (deadline {_deadline(rows, kind)})", fontsize=9)
        axes[0, j].set_yscale("log")
        axes[1, j].set_ylim(-3, 103)
        axes[0, 0].set_ylabel("median detection delay, min")
        axes[1, 0].set_ylabel("detected within the deadline, % of runs")
        for ax in axes[:, j]:
            ax.set_xscale("log")
            ax.set_xlim(0.7 * min(budgets), 1.4 * max(budgets))
            ax.grid(alpha=0.3, which="both")
        axes[0, j].yaxis.set_major_formatter(ScalarFormatter())
        axes[0, j].yaxis.set_minor_formatter(NullFormatter())
        axes[1, j].set_xlabel("false alarm budget, episodes / day")
    b = np.array(sorted({r["budget_per_day"] for r in rows}))
    ax = axes[0, -1]
    ax.plot(b, b, "k--", lw=1)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_title("held-out false alarms / day, 95 % (v: none,\nbelow the bound)", fontsize=9)
    ax.set_xlabel("budget, episodes / day")
    ax.grid(alpha=0.3, which="both")
    axes[1, -1].axis("off")
    axes[1, -1].legend(*axes[0, 0].get_legend_handles_labels(), loc="center", fontsize=9,
                       title="hollow: rate rests on\ntoo few normal hours", title_fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_atomic(Path(path), lambda p: fig.savefig(p, dpi=100, format="png"))
    plt.close(fig)


def in_time(bound_run: dict) -> bool:
    """Whether a run's detectability bound (``detection.detectability``) reaches 1/2 within its kind's deadline."""
    d = bound_run["delay_min"]
    return d is not None and d * 60 <= O.DEADLINE_S.get(bound_run["kind"], math.inf)


def by_magnitude(runs: list[Run], cals: dict[str, list[dict]], budget: float, bound: dict[str, dict], warmup: int,
                 merge_gap: int, min_duration: int = 1, anchor: str | None = None) -> dict:
    """Per fault kind and magnitude at one ``budget``: the share of runs each detector of ``cals`` (one
    calibration each, at that budget) detects within the deadline, beside the share of runs whose detectability
    bound (``bound``: ``detection.detectability`` per run name) reaches 1/2 within it. A fault the plant does not
    reveal in time (the bound below 1) is marked "not revealed": no detector can be asked to find it there; one
    that the model-based ``anchor`` detector (the EKF on the plant's equations) misses in some runs, "anchor
    misses". Returns {"rows" [{"kind", "magnitude", "runs", "bound", "revealed", "anchor_misses", detector:
    share}], "text" (a markdown table)}."""
    rows = judge(runs, cals, [budget], warmup, merge_gap, min_duration, by_magnitude=True)
    table: dict[tuple[str, float], dict] = {}
    for r in rows:
        kind, mag = r["kind"].split(":")
        entry = table.setdefault((kind, float(mag)), {"kind": kind, "magnitude": float(mag), "runs": r["runs"]})
        entry[r["detector"]] = r["within_deadline"]
    for (kind, mag), entry in table.items():
        these = [d for d in bound.values() if d["kind"] == kind and float(d["magnitude"]) == mag]
        entry["bound"] = float(np.mean([in_time(d) for d in these])) if these else None
        entry["revealed"] = entry["bound"] is None or entry["bound"] >= 1
        entry["anchor_misses"] = anchor is not None and entry.get(anchor, 1) < 1
    kinds = kinds_of([{"kind": k} for k, _ in table])  # abrupt faults first
    ordered = [table[key] for key in sorted(table, key=lambda km: (kinds.index(km[0]), km[1]))]
    dets = list(cals)
    head = ["fault", "magnitude", "runs", "bound", *dets, ""]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    pct = lambda v: "-" if v is None else f"{100 * v:.0f}"  # noqa: E731
    for e in ordered:
        lines.append("| " + " | ".join([e["kind"], f"{e['magnitude']:g}", str(e["runs"]), pct(e["bound"]),
                                        *(pct(e.get(d)) for d in dets),
                                        "; ".join(([] if e["revealed"] else ["not revealed"])
                                                  + ([f"{anchor} misses"] if e["anchor_misses"] else []))])
                     + " |")
    return {"rows": ordered, "text": "\n".join(lines)}
