"""How well could any model predict these reactor runs? The reactor's own equations, scored beside an evaluation.

    python examples/prediction_floor.py REPORT [--out DIR] [--results [FILE]]   (the table into docs/results.md)

REPORT is the folder of a ``worldmodel evaluate`` report on reactor recordings. On the same held-out windows, the
physics forecast (plants/reactor/forecast.py) starts from the true state recorded at the end of each context and
integrates the reactor's equations under the recorded coolant, with the unmeasured disturbances known (their
true future values) or held at their present values. It is scored exactly as the report scores its models
(normalised by the first checkpoint's training statistics), so the table shows how far each model is from the
best forecast the data allows: with known disturbances, what remains is the instruments' noise and the
spectrometer's baseline random walk, which no predictor can forecast.

Writes DIR/floor.json (the report's models and the two physics forecasts, in metrics.json's layout) and
DIR/floor.png (error vs horizon); DIR defaults to REPORT. Prints the table and, at horizon 20, each model's share
of the gain over the best linear baseline that the physics forecast reaches.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import common
from plants.reactor.forecast import DISTURBANCES, forecast
from plants.recording import Columns, RecordingError, read
from plants.files import write_text_atomic
from worldmodel.checkpoint import CheckpointError
from worldmodel.data import readings
from worldmodel.evaluation.evaluate import score
from worldmodel.checkpoint import load_model

NAMES = {"known": "physics, known disturbances", "held": "physics, held disturbances"}


def pick(channels: dict[str, dict], columns, rows=slice(None)) -> np.ndarray:
    """(T, O) from {topic: {field: (T,) or (T, n)}} in the order of a checkpoint's columns (``Columns`` or the
    stored [(topic, field, size)]), the order of the report's dimensions."""
    parts = [np.asarray(channels[c.topic][c.field])[rows] for c in Columns.of(columns)]
    return np.concatenate([p.reshape(len(p), -1) for p in parts], -1).astype(np.float64)


def physics_forecasts(report: dict, cols) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """({mode: (N, H, O)} forecasts, truth (N, H, O), run id (N,)) over the report's windows; ``cols`` the first
    checkpoint's columns."""
    C, H, cols = report["config"]["context"], report["config"]["horizon"], Columns.of(cols)
    recs, preds, truth, runs = {}, {m: [] for m in DISTURBANCES}, [], []
    for w in report["data"]["windows"]:
        if w["run"] not in recs:
            recs[w["run"]] = read(w["run"])
        rec, s = recs[w["run"]], w["start"] + C - 1  # the last observed sample
        recorded = {t: rec.channel(t).data for t in cols.topics}
        truth.append(pick(recorded, cols, slice(s + 1, s + 1 + H)))
        for mode in DISTURBANCES:
            preds[mode].append(pick(forecast(rec, s, H, mode), cols))
        runs.append(list(recs).index(w["run"]))
    return {m: np.stack(p) for m, p in preds.items()}, np.stack(truth), np.array(runs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("report", type=Path, help="folder of a worldmodel evaluate report (its metrics.json)")
    ap.add_argument("--out", type=Path, default=None, help="where floor.json and floor.png go (default: REPORT)")
    from worldmodel.results import add_flag, code, write_section

    add_flag(ap)
    args = ap.parse_args()
    path = args.report / "metrics.json" if args.report.is_dir() else args.report
    try:
        report = json.loads(path.read_text())
        if report.get("schema") != "worldmodel-evaluation":
            raise ValueError("not a worldmodel evaluate report")
        if report["data"]["plant"] != "cstr":
            raise ValueError(f"the physics forecast is the reactor's; this report is on {report['data']['plant']!r}")
        model, state = load_model(report["checkpoints"][0]["path"])
        std = model.obs_std.numpy().astype(np.float64)
        preds, truth, runs = physics_forecasts(report, state["data"]["columns"])
    except (OSError, ValueError, KeyError, RuntimeError, RecordingError, CheckpointError) as exc:
        print(f"prediction_floor: {path}: {exc}", file=sys.stderr)
        return 2
    channels = report["data"]["channels"]
    fitted = readings.from_described(report["data"]["readings"])
    threshold = report["config"]["lab_threshold"]
    merged = {"config": report["config"], "data": report["data"], "models": dict(report["models"])}
    for mode, pred in preds.items():
        merged["models"][NAMES[mode]] = {"kind": "physics", "disturbances": mode,
                                        **score(pred, None, truth, std, runs, channels, threshold, fitted)}
    out = args.out or path.parent
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "floor.json", json.dumps(merged, indent=1))
    common.nmse_overlay(merged, out / "floor.png", "open-loop error against the reactor's own forecast")
    lines = [common.table(merged)]
    h = min(20, report["config"]["horizon"])
    at = {name: m["nmse"]["mean"][h - 1] for name, m in merged["models"].items()}
    linear = min((v for n, v in at.items() if report["models"].get(n, {}).get("kind") == "arx"), default=None)
    best = at[NAMES["known"]]
    if linear is not None and linear > best:
        lines.append(f"\nat horizon {h}: best linear baseline {linear:.4f}, physics forecast {best:.4f} "
                     f"(ratio {best / linear:.2f})")
        for name, m in report["models"].items():
            if m["kind"] == "world_model":
                lines.append(f"  {name}: {at[name]:.4f} (ratio {at[name] / linear:.2f}), "
                             f"{(linear - at[name]) / (linear - best):.0%} of the physics forecast's gain over it")
    print("\n".join(lines))
    print(f"\nwrote {out / 'floor.json'}, {out / 'floor.png'}")
    if args.results:
        cfg, data = report["config"], report["data"]
        body = (f"Normalised MSE on the held-out windows of `{path}` ({len(data['windows'])} windows, context "
                f"{cfg['context']}, horizon {cfg['horizon']}).\n\n" + code("\n".join(lines)))
        print(f"wrote section prediction-floor of {write_section('prediction-floor', body, args.results)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
