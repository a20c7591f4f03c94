"""The monitor's alarms in Rerun recordings: beside a rollout's surprise panel, or in a recording of their own.

Entities (docs/rerun-layout.md): ``/{run}/alarms/lane{j}`` (StateChange intervals, overlapping alarms on separate
lanes), ``/{run}/alarms/log`` (a TextLog line at each alarm's start), ``/{run}/alarms/threshold`` and
``/{run}/alarms/score`` (Scalars, one value per step). A saved recording gets alarms by being rewritten whole under
a temporary name, its layout property (see :mod:`.writer`) and blueprint rebuilt.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import rerun as rr

from .writer import blueprint, entity, recording, saving, timelines


def write_monitor(path, runs, properties: dict, add: bool) -> None:
    """Every monitored run's alarms, smoothed score and threshold (``monitoring.stream.RunMonitor``s, finished)
    into the Rerun recording ``path``: added to it where it is a saved rollout recording (``add``), else into a new
    recording with ``properties`` and a tab per run."""
    if add:
        for r in runs:
            log_alarms(path, r.summary()["alarms"], r.threshold_series(), run=r.name, score_series=r.series("smoothed"))
        return
    with recording(path, properties) as (rec, layout):
        for r in runs:
            log_alarms(rec, r.summary()["alarms"], r.threshold_series(), run=r.name, score_series=r.series("smoothed"))
            layout["runs"].append({"name": r.name, "series": [], "images": [], "world": False, "horizon": 1,
                                   "dt_s": r.dt_s})


def log_alarms(rec_or_path, alarms: list[dict], threshold_series=None, run: str | None = None,
               score_series=None) -> None:
    """Add alarms to a rollout layout: ``/{run}/alarms/lane{j}`` (StateChange intervals, overlapping alarms on
    separate lanes), ``/{run}/alarms/log`` (TextLog at each start), and optionally ``/{run}/alarms/threshold`` and
    ``/{run}/alarms/score`` (Scalars, one value per step from step 0).

    An alarm is {"start_step", "end_step" (inclusive), "start_s", "end_s" (the recording's clock, seconds),
    "score", "channels": [str]} (and "start_min", "end_min" for a plant whose clock counts minutes).
    rec_or_path: an open RecordingStream (``run`` required) or a saved .rrd, rewritten atomically with earlier
    alarms of that run replaced (``run`` defaults to its first run; a run it does not hold gets a tab of its own).
    """
    if isinstance(rec_or_path, rr.RecordingStream):
        if run is None:
            raise ValueError("log_alarms on a live recording needs run= (the run's entity name)")
        return _log_alarms(rec_or_path, run, alarms, threshold_series, score_series)
    from rerun.chunk import RrdReader

    path = Path(rec_or_path)
    if not path.is_file():
        raise OSError(f"{path}: no such recording")
    try:
        reader = RrdReader(path)
        entry = reader.recordings()[0]
        props = _properties(reader.stream(store=entry))
    except (IndexError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{path}: not a readable worldmodel recording ({exc})") from None
    layout = json.loads(props.pop("layout"))
    run = run or layout["runs"][0]["name"]
    if run not in [r["name"] for r in layout["runs"]]:  # a run the file does not draw yet: a tab of its own
        layout["runs"].append({"name": run, "series": [], "images": [], "world": False, "horizon": 1, "dt_s": 1.0})
    rec = rr.RecordingStream(entry.application_id, recording_id=entry.recording_id, send_properties=False)
    with saving(rec, path, default_blueprint=blueprint(layout)):
        rec.send_chunks(reader.stream(store=entry).drop(content=[f"{entity(run, 'alarms')}/**",
                                                                 "/__properties/worldmodel"]))
        rec.send_property("worldmodel", rr.AnyValues(layout=json.dumps(layout), **props))
        _log_alarms(rec, run, alarms, threshold_series, score_series)


def _t_ns(alarm: dict, end: str) -> int:
    """An alarm's start or end, ns on the recording's clock (an older monitor's alarms give minutes only)."""
    return round(alarm[f"{end}_s"] * 1e9) if f"{end}_s" in alarm else round(alarm[f"{end}_min"] * 60e9)


def _span(alarm: dict) -> str:
    """'1.00-2.00 min' for a plant that counts minutes, else '60-120 s'."""
    if "start_min" in alarm:
        return f"{alarm['start_min']:.2f}-{alarm['end_min']:.2f} min"
    return f"{alarm['start_s']:.4g}-{alarm['end_s']:.4g} s"


def _properties(stream) -> dict:
    """The recording property ``worldmodel`` as {name: first value}."""
    for chunk in stream.filter(content="/__properties/worldmodel"):
        batch = chunk.to_record_batch()
        return {name: batch.column(name)[0].as_py()[0] for name in batch.column_names if not name.startswith("rerun")}
    raise ValueError("it has no worldmodel layout property")


def _log_alarms(rec, run: str, alarms: list[dict], threshold_series, score_series) -> None:
    ends: list[int] = []  # last step of each lane's latest alarm
    rows: dict[int, tuple[list, list, list]] = {}
    for a in sorted(alarms, key=lambda a: a["start_step"]):
        lane = next((i for i, e in enumerate(ends) if e < a["start_step"] - 1), len(ends))
        if lane == len(ends):
            ends.append(-2)
        ends[lane] = int(a["end_step"])
        label = f"alarm, score {a['score']:.3g}" + (f": {', '.join(a['channels'])}" if a.get("channels") else "")
        s, t, state = rows.setdefault(lane, ([], [], []))
        s += [int(a["start_step"]), int(a["end_step"]) + 1]  # the lane resets after the last alarmed step
        t += [_t_ns(a, "start"), _t_ns(a, "end") + 1]
        state += [label, ""]
    for lane, (s, t, state) in rows.items():
        rec.send_columns(entity(run, "alarms", f"lane{lane}"), timelines(s, t), rr.StateChange.columns(state=state))
    if alarms:
        a = sorted(alarms, key=lambda a: a["start_step"])
        rec.send_columns(entity(run, "alarms", "log"),
                         timelines([x["start_step"] for x in a], [_t_ns(x, "start") for x in a]),
                         rr.TextLog.columns(text=[f"alarm from step {x['start_step']} to {x['end_step']} "
                                                  f"({_span(x)}), score {x['score']:.3g}, channels "
                                                  f"{', '.join(x['channels'])}" for x in a], level=["WARN"] * len(a)))
    for name, values in (("threshold", threshold_series), ("score", score_series)):
        if values is None:
            continue
        v = np.asarray(values, np.float64).reshape(-1)
        rec.send_columns(entity(run, "alarms", name), [rr.TimeColumn("step", sequence=np.arange(len(v)))],
                         rr.Scalars.columns(scalars=v))
