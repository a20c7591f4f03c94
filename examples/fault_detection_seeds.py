"""The fault-detection targets over several training seeds: per target at 1 false alarm a day, every seed's value,
their mean and spread (min to max), from the OUT folders of ``examples/fault_detection.py`` (one per seed).

    python examples/fault_detection_seeds.py OUT [OUT ...] [--results [FILE]]

Reads each OUT/fault_curve.json (its "targets") and OUT/fault_detection.json (the seed and the model's training
steps). A target counts as met over the seeds only where every seed meets it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def load(out: Path, detector: str = "wm_surprise", confidence: float | None = None) -> dict:
    """{"seed", "steps", "targets" {name: target}} of one fault_detection.py folder, for ``detector`` (a folder
    written before the targets were kept per detector has wm_surprise's alone), with the thresholds calibrated at
    the margin of held-out ``confidence`` (None: at the target)."""
    curve, tab = (json.loads((out / f).read_text()) for f in ("fault_curve.json", "fault_detection.json"))
    if "targets" not in curve:
        raise ValueError(f"{out}/fault_curve.json has no targets: rerun examples/fault_detection.py --reuse there")
    targets = curve["targets"]
    if confidence is not None:
        margins = curve.get("margin_targets", {})
        if str(confidence) not in margins:
            raise ValueError(f"{out}/fault_curve.json has no targets at held-out confidence {confidence:g} (it has "
                             f"{', '.join(margins) or 'none'}): rerun examples/fault_detection.py --reuse "
                             f"--held-out-confidence {confidence:g} there")
        targets = margins[str(confidence)]["targets"]
    if isinstance(targets, dict):
        if detector not in targets:
            raise ValueError(f"{out}/fault_curve.json has no targets of {detector} (it has {', '.join(targets)})")
        targets = targets[detector]
    elif detector != "wm_surprise":
        raise ValueError(f"{out}/fault_curve.json has wm_surprise's targets only: rerun examples/fault_detection.py "
                         f"--reuse there")
    setup = tab["setup"]
    return {"seed": setup["seed"], "steps": setup["checkpoint_step"], "targets": {t["name"]: t for t in targets}}


def summary(runs: list[dict], tuning: int | None = None) -> str:
    """A markdown table: one row per target, a column per seed, then mean [min, max] and whether all meet it. A
    row scored against the EKF bound (where the bound misses the goal) exists only for the seeds where it does;
    a seed without it is judged by the row's plain goal."""
    names: list[str] = []
    for r in runs:  # every seed's targets, in order: a seed's rows against the bound after their plain row
        for n in r["targets"]:
            if n not in names:
                plain = n.split(", against ")[0]
                names.insert(names.index(plain) + 1 if plain in names and plain != n else len(names), n)
    head = ["target", "goal"] + [f"seed {r['seed']} ({r['steps']} steps{', tuning' if r['seed'] == tuning else ''})"
                                 for r in runs] + ["mean [min, max]", "met by every seed"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for n in names:
        against = ", against " in n
        ts = [r["targets"].get(n) for r in runs]
        vals = [None if t is None or t["value"] is None else float(t["value"]) for t in ts]
        cells = ["-" if t is None else ("-" if v is None else f"{v:.3g}") + ("" if t["met"] else " ✗")
                 + (f" ({t['target']})" if against else f" ({t['reference']})" if t.get("reference") else "")
                 for t, v in zip(ts, vals)]
        known = [v for v in vals if v is not None]
        spread = f"{np.mean(known):.3g} [{min(known):.3g}, {max(known):.3g}]" if known else "-"
        plain = [r["targets"].get(n.split(", against ")[0]) for r in runs]
        every = all(t["met"] if t is not None else (against and p is not None and p["met"])
                    for t, p in zip(ts, plain))
        goal = "the EKF's share" if against else next(t["target"] for t in ts if t is not None)
        out.append("| " + " | ".join([n, goal, *cells, spread, "yes" if every else "no"]) + " |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("outs", nargs="+", type=Path, help="fault_detection.py output folders, one per seed")
    ap.add_argument("--detector", default="wm_surprise",
                    help="whose targets: a world-model detector of fault_detection.py (wm_surprise, wm_cusum, "
                         "wm_combined, wm_parity: the monitor's default terms)")
    ap.add_argument("--tuning-seed", type=int, default=None, metavar="N",
                    help="the seed the design was tuned on: marked so in its column")
    ap.add_argument("--held-out-confidence", type=float, default=None, metavar="P",
                    help="the targets with the thresholds calibrated at the margin of held-out confidence P")
    from worldmodel.results import add_flag, write_section

    add_flag(ap)
    args = ap.parse_args()
    try:
        runs = [load(o, args.detector, args.held_out_confidence) for o in args.outs]
    except (OSError, ValueError, KeyError) as exc:
        sys.exit(f"fault_detection_seeds: error: {exc}")
    text = summary(runs, args.tuning_seed)
    print(text)
    if args.results:
        seeds = ", ".join(str(r["seed"]) for r in runs)
        margin = "" if args.held_out_confidence is None else \
            f", calibrated at the margin of held-out confidence {args.held_out_confidence:g}"
        body = (f"The targets of {args.detector} at 1 false alarm a day{margin} over training seeds {seeds} (✗: "
                f"missed); a median-delay ratio is '-' where the best classical detector (named beside it) misses "
                f"more than half the runs "
                f"(met where the monitor does not). Each seed's tables are in its fault-detection sections.\n\n" + text)
        name = "fault-detection-seeds" + ("" if args.held_out_confidence is None else
                                          f"-margin-{round(100 * args.held_out_confidence)}")
        print(f"wrote section {name} of {write_section(name, body, args.results)}")


if __name__ == "__main__":
    main()
