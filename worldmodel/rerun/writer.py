"""Rerun recordings (.rrd) of rollouts and counterfactuals; with :mod:`.alarms` (the monitor's alarms), the only
code that imports rerun.

Entity layout, timelines and the default blueprint: docs/rerun-layout.md. Everything is sent columnar
(``send_columns``: one call per entity and kind, never one per step), on two timelines: ``step`` (sequence, the
sample index) and ``sim_time`` (duration, the recording's simulated time). A recording is kept in memory, then
written under a temporary name in the target folder and renamed when complete (:func:`saving`: a full disk is one
error, not a hang). The layout (which runs, signals, images, 3D views) is stored as JSON in the recording property
``worldmodel``, so ``alarms.log_alarms`` can rebuild the blueprint of a saved file.
"""

from __future__ import annotations

import json
import uuid
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from plants.files import replacing
from plants.recording import Columns
from plants.recording.columns import group_name
from worldmodel.outputs import writing

APP_ID = "worldmodel"
MAX_SERIES_VIEWS = 16
"""Signal plots (one per observation field) in a run's default grid; further fields are in the file, one click
away in the entity tree."""
REAL, IMAGINED, BAND, KL, THRESHOLD = (90, 90, 90), (230, 120, 20), (230, 120, 20), (40, 110, 220), (200, 30, 30)
GHOST_ALPHA = 80
IMAGE_MIN_SIZE = 33
"""Fields with at least this many values (the reactor's spectrum) are drawn as images, not as series."""


def entity(*parts) -> str:
    """An entity path from unescaped parts ('run-00003', 'T_K', ...)."""
    return "/" + "/".join(rr.escape_entity_path_part(str(p)) for p in parts)


def column_names(columns) -> list[tuple[tuple[str, ...], str, str, str, int]]:
    """(entity parts, label, topic, field, field size) of every observation column, in column order. Parts are
    (group, field) for a scalar field and (group, field, i) for index i of an array field; group is the topic as a
    name ('/cstr/sensors' -> 'cstr_sensors'); label 'T_K' or 'qpos_2'. columns: :class:`plants.recording.Columns`
    or its stored form."""
    out = []
    for c, i in Columns.of(columns).dimensions():
        parts = (group_name(c.topic), c.field) if i is None else (group_name(c.topic), c.field, str(i))
        out.append((parts, c.field if i is None else f"{c.field}_{i}", c.topic, c.field, c.size))
    return out


def _fields(cols) -> list[list[str]]:
    """[group, field] of the plotted (not image) fields, in order: one plot each."""
    out = []
    for parts, _, _, _, size in cols:
        if size < IMAGE_MIN_SIZE and list(parts[:2]) not in out:
            out.append(list(parts[:2]))
    return out


def timelines(steps: np.ndarray, t_ns: np.ndarray) -> list:
    """The two timelines of steps (n,): ``step`` (sequence) and ``sim_time`` (t_ns (n,) int64 ns, duration)."""
    return [rr.TimeColumn("step", sequence=np.asarray(steps, np.int64)),
            rr.TimeColumn("sim_time", duration=np.asarray(t_ns, np.int64).astype("timedelta64[ns]"))]


@contextmanager
def saving(rec: rr.RecordingStream, path, default_blueprint=None):
    """Record ``rec`` into memory while the block runs, then write it to ``path`` atomically (when the block ends
    without an exception). Rerun's file sink is not used: on a full disk it blocks for good in its flush (and
    Ctrl-C with it), and past a file-size limit it leaves a cut file under the final name; a write from Python
    raises instead (``NoSpaceError`` naming ``path``). default_blueprint: sent as the recording's default."""
    path = Path(path)
    stream = rec.binary_stream()
    try:
        if default_blueprint is not None:
            rec.send_blueprint(default_blueprint, make_active=False, make_default=True)
        yield
        rec.flush()
        data = stream.read()
    finally:
        rec.disconnect()
    with writing(path), replacing(path) as tmp:
        tmp.write_bytes(data or b"")


@contextmanager
def recording(path, properties: dict, recording_id: str | None = None):
    """(RecordingStream, layout) saving to ``path``, atomically on a clean exit (:func:`saving`). Log runs with
    :func:`log_run` / :func:`log_whatif` and append what they return to ``layout["runs"]``; on exit the layout's
    default blueprint is sent, and the layout with ``properties`` (flat JSON-able values) is stored as the property
    ``worldmodel``. The recording id is derived from ``properties`` unless given, so the same inputs give the same
    id."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rid = recording_id or str(uuid.uuid5(uuid.NAMESPACE_URL, json.dumps(properties, sort_keys=True, default=str)))
    rec = rr.RecordingStream(APP_ID, recording_id=rid)
    layout: dict = {"runs": []}
    with saving(rec, path):
        yield rec, layout
        rec.send_property("worldmodel", rr.AnyValues(layout=json.dumps(layout), **{
            k: v if isinstance(v, (int, float, str, bool)) else json.dumps(v, default=str)
            for k, v in properties.items()}))
        rec.send_recording_name(f"worldmodel {properties.get('command', '')}: "
                                + ", ".join(r["name"] for r in layout["runs"]))
        rec.send_blueprint(blueprint(layout))


def write_rollouts(path, results, properties: dict, cfg) -> None:
    """The recording ``path`` of rollouts (``rollout.RunRollout``s, drawn as ``cfg``, a ``RolloutConfig``, made them)
    with ``properties``: one tab per run."""
    with recording(path, properties) as (rec, layout):
        for r in results:
            layout["runs"].append(log_run(rec, r, cfg.every, cfg.quantiles))


def write_whatif(path, w, real: np.ndarray, real_action: np.ndarray, t_ns: np.ndarray, columns, before: int,
                 properties: dict, quantiles=(0.1, 0.5, 0.9), *, sample_period_s: float) -> None:
    """The recording ``path`` of one counterfactual (see :func:`log_whatif`) with ``properties``."""
    with recording(path, properties) as (rec, layout):
        layout["runs"].append(log_whatif(rec, w, real, real_action, t_ns, columns, before, quantiles,
                                         sample_period_s=sample_period_s))


# --- one run -----------------------------------------------------------------------------------------------

def lanes(horizon: int, every: int) -> int:
    """Entities needed so that forecasts (H + 1 steps, one every R steps) never overlap in one entity and leave a
    step between them for a Clear (a hole in the plotted line)."""
    return (horizon + 1) // every + 1


def log_run(rec, r, every: int, quantiles) -> dict:
    """Log one :class:`worldmodel.rerun.rollout.RunRollout`; returns its part of the layout."""
    run, T = Path(r.name).stem, len(r.t_ns)
    steps, t_ns = np.arange(T), np.asarray(r.t_ns)
    f = r.forecast
    H, n_lanes = f.quantiles.shape[2] - 1, lanes(f.quantiles.shape[2] - 1, every)
    names = [f"q{round(100 * quantiles[0])}", "median", f"q{round(100 * quantiles[2])}"]
    cols, images = column_names(r.columns), []
    for o, (parts, col, topic, field, size) in enumerate(cols):
        if size >= IMAGE_MIN_SIZE:
            continue
        base = (run, "signals", *parts)
        unit = r.units.get((topic, field), "")
        rec.log(entity(*base, "real"), rr.SeriesLines(names=[f"{col} ({unit})" if unit else col], colors=[REAL]),
                static=True)
        rec.send_columns(entity(*base, "real"), timelines(steps, t_ns), rr.Scalars.columns(scalars=r.real[:, o]))
        for lane in range(n_lanes):
            a = f.anchors[lane::n_lanes]
            if not len(a):
                continue
            s = (a[:, None] + np.arange(H + 1)).ravel()
            ok = s < T
            q = f.quantiles[:, lane::n_lanes, :, o].reshape(3, -1).T[ok]
            imagined, band = entity(*base, "imagined", f"lane{lane}"), entity(*base, "spread", f"lane{lane}")
            rec.log(imagined, rr.SeriesLines(names=[f"{col} {n}" for n in names], colors=[IMAGINED] * 3,
                                             widths=[0.75, 2.0, 0.75]), static=True)
            rec.log(band, rr.Measurements.from_fields(names=[f"{col} mean ± std"], colors=[BAND]), static=True)
            rec.send_columns(imagined, timelines(s[ok], t_ns[s[ok]]), rr.Scalars.columns(scalars=q.astype(np.float64)))
            rec.send_columns(band, timelines(s[ok], t_ns[s[ok]]), rr.Measurements.columns(
                values=f.mean[lane::n_lanes, :, o].ravel()[ok], variances=f.var[lane::n_lanes, :, o].ravel()[ok]))
            gap = a + H + 1
            gap = gap[gap < T]
            if len(gap):
                for e in (imagined, band):
                    rec.send_columns(e, timelines(gap, t_ns[gap]), rr.Clear.columns(is_recursive=[False] * len(gap)))
    latest, _ = f.latest()
    for c, span in Columns.of(r.columns).spans():
        if c.size >= IMAGE_MIN_SIZE:
            group = group_name(c.topic)
            lo, hi = float(np.min(r.real[:, span])), float(np.max(r.real[:, span]))
            for kind, values in (("real", r.real), ("reconstructed", r.pred), ("imagined", latest)):
                tensor = np.ascontiguousarray(values[:, span].T, np.float32)  # (size, T)
                rec.log(entity(run, "images", group, c.field, kind),
                        rr.Tensor(tensor, dim_names=[c.field, "step"], value_range=(lo, hi)), static=True)
            images.append([group, c.field])
    _log_kl(rec, run, r, steps, t_ns)
    for i, e in enumerate(r.events):
        ev_steps, states = [e["start"]], [e["label"]]
        if e["end"] + 1 < T:
            ev_steps.append(e["end"] + 1)
            states.append("")
        rec.send_columns(entity(run, "events", f"{i}_{e['kind'] or 'event'}"), timelines(ev_steps, t_ns[ev_steps]),
                         rr.StateChange.columns(state=states))
    world = r.bodies is not None and _log_bodies(rec, run, r.bodies, steps, t_ns)
    return {"name": run, "series": _fields(cols), "images": images, "world": bool(world), "horizon": H,
            "dt_s": r.sample_period_s}


def _log_kl(rec, run: str, r, steps, t_ns) -> None:
    rec.log(entity(run, "kl", "total"), rr.SeriesLines(names=["KL(posterior || prior), nats"], colors=[KL]),
            static=True)
    rec.send_columns(entity(run, "kl", "total"), timelines(steps, t_ns), rr.Scalars.columns(scalars=r.kl))
    if r.threshold is not None:
        rec.log(entity(run, "kl", "threshold"), rr.SeriesLines(names=[f"alarm threshold ({r.threshold_source})"],
                                                               colors=[THRESHOLD]), static=True)
        rec.send_columns(entity(run, "kl", "threshold"), timelines(steps, t_ns),
                         rr.Scalars.columns(scalars=np.full(len(steps), r.threshold)))
    rec.log(entity(run, "kl", "per_variable"), rr.Tensor(np.ascontiguousarray(r.kl_terms.T, np.float32),
                                                         dim_names=["variable", "step"]), static=True)


# --- MuJoCo bodies -------------------------------------------------------------------------------------------

def _rotate(q_wxyz, v) -> np.ndarray:
    w, u = q_wxyz[0], np.asarray(q_wxyz[1:], np.float64)
    v = np.asarray(v, np.float64)
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def _xyzw(q_wxyz) -> list[float]:
    w, x, y, z = (float(c) for c in q_wxyz)
    return [x, y, z, w]


def geom_archetype(g: dict, alpha: int | None = None):
    """(archetype class, its fields) of a Rerun primitive for one MuJoCo geom (pose in its body's frame): box,
    sphere / ellipsoid, capsule, cylinder; plane as a thin box; mesh, hfield and sdf as their bounding boxes.
    None for geoms MuJoCo hides by default (group >= 3) or draws fully transparent."""
    if g["group"] >= 3 or g["rgba"][3] <= 0:
        return None
    rgba = [int(round(255 * c)) for c in g["rgba"]]
    if alpha is not None:
        rgba[3] = alpha
    kind, s, pos, q = g["type"], g["size"], np.asarray(g["pos"], np.float64), g["quat"]
    common = {"colors": [rgba], "quaternions": [_xyzw(q)], "fill_mode": [rr.components.FillMode.Solid]}
    if kind == "box":
        return rr.Boxes3D, {"half_sizes": [s[:3]], "centers": [pos], **common}
    if kind == "plane":
        return rr.Boxes3D, {"half_sizes": [[s[0] or 10.0, s[1] or 10.0, 5e-4]], "centers": [pos], **common}
    if kind in ("sphere", "ellipsoid"):
        return rr.Ellipsoids3D, {"half_sizes": [[s[0]] * 3 if kind == "sphere" else s[:3]], "centers": [pos],
                                 **common}
    if kind == "capsule":  # Rerun's capsule starts at its translation and runs along +z
        return rr.Capsules3D, {"lengths": [2 * s[1]], "radii": [s[0]],
                               "translations": [pos - _rotate(q, [0, 0, s[1]])], **common}
    if kind == "cylinder":
        return rr.Cylinders3D, {"lengths": [2 * s[1]], "radii": [s[0]], "centers": [pos], **common}
    a = g["aabb"]
    return rr.Boxes3D, {"half_sizes": [a[3:]], "centers": [pos + _rotate(q, a[:3])], **common}


def _log_bodies(rec, run: str, bodies: dict, steps, t_ns) -> bool:
    rec.log(entity(run, "world"), rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    names = bodies["names"]
    ghost = bodies["ghost_xpos"] is not None
    first = int(np.argmax(np.isfinite(bodies["ghost_xpos"][:, 0, 0]))) if ghost else 0
    for i, g in enumerate(bodies["geoms"]):
        gname = f"{i}_{g['name']}"
        if (arch := geom_archetype(g)) is not None:
            kind, fields = arch
            rec.log(entity(run, "world", "real", g["body"], gname), kind(**fields), static=True)
        if ghost and g["body"] != "world" and (arch := geom_archetype(g, GHOST_ALPHA)) is not None:
            kind, fields = arch  # one row at the first forecast: no ghost before it
            rec.send_columns(entity(run, "world", "imagined", g["body"], gname), timelines([first], t_ns[[first]]),
                             kind.columns(**fields))
    for b, name in enumerate(names):
        quat = bodies["real_xquat"][:, b][:, [1, 2, 3, 0]]
        rec.send_columns(entity(run, "world", "real", name), timelines(steps, t_ns),
                         rr.Transform3D.columns(translation=bodies["real_xpos"][:, b], quaternion=quat))
        if ghost:
            ok = np.isfinite(bodies["ghost_xpos"][:, b, 0])
            rec.send_columns(entity(run, "world", "imagined", name), timelines(steps[ok], t_ns[ok]),
                             rr.Transform3D.columns(translation=bodies["ghost_xpos"][ok, b],
                                                    quaternion=bodies["ghost_xquat"][ok, b][:, [1, 2, 3, 0]]))
    return True


# --- counterfactuals ------------------------------------------------------------------------------------------

PALETTE = ((230, 120, 20), (40, 160, 70), (150, 60, 200), (20, 150, 200), (200, 40, 120), (120, 120, 0))


def spec_label(i: int, spec: str) -> str:
    """The entity name of counterfactual i: 'const:295' -> '2_const_295', 'step:+5@3' -> '3_step_plus5_at_3'."""
    text = spec.replace("+", "plus").replace("@", "_at_").replace("-", "minus")
    return f"{i}_" + "".join(c if c.isalnum() or c in "_." else "_" for c in text)


def log_whatif(rec, w, real: np.ndarray, real_action: np.ndarray, t_ns: np.ndarray, columns, before: int,
               quantiles=(0.1, 0.5, 0.9), *, sample_period_s: float) -> dict:
    """Log a :class:`worldmodel.rerun.whatif.WhatIf` beside the recorded values of steps at - before .. at + H;
    steps past the recording's end are stamped ``sample_period_s`` (seconds) apart."""
    run, T, H = Path(w.name).stem, len(t_ns), w.actions.shape[1]
    window = np.arange(max(0, w.at - before), min(T, w.at + H + 1))
    labels = [spec_label(i, s) for i, s in enumerate(w.specs)]
    lo, hi = (f"q{round(100 * q)}" for q in (quantiles[0], quantiles[2]))
    cols = column_names(columns)
    for o, (parts, col, _, _, size) in enumerate(cols):
        if size >= IMAGE_MIN_SIZE:
            continue
        base = (run, "whatif", "signals", *parts)
        rec.log(entity(*base, "real"), rr.SeriesLines(names=[f"{col} recorded"], colors=[REAL]), static=True)
        rec.send_columns(entity(*base, "real"), timelines(window, t_ns[window]),
                         rr.Scalars.columns(scalars=real[window, o]))
        times = _future(w.at + np.arange(H + 1), t_ns, sample_period_s)
        for k, (label, spec) in enumerate(zip(labels, w.specs)):
            colour = PALETTE[k % len(PALETTE)]
            rec.log(entity(*base, label), rr.SeriesLines(names=[f"{spec} {lo}", f"{spec} median", f"{spec} {hi}"],
                                                         colors=[colour] * 3, widths=[0.75, 2.0, 0.75]), static=True)
            rec.send_columns(entity(*base, label), times,
                             rr.Scalars.columns(scalars=w.quantiles[:, k, :, o].T.astype(np.float64)))
    for a in range(real_action.shape[1]):
        rec.log(entity(run, "whatif", "actions", f"a{a}", "real"), rr.SeriesLines(names=["recorded"], colors=[REAL]),
                static=True)
        rec.send_columns(entity(run, "whatif", "actions", f"a{a}", "real"), timelines(window, t_ns[window]),
                         rr.Scalars.columns(scalars=real_action[window, a]))
        times = _future(w.at + np.arange(H), t_ns, sample_period_s)
        for k, label in enumerate(labels):
            rec.log(entity(run, "whatif", "actions", f"a{a}", label),
                    rr.SeriesLines(names=[w.specs[k]], colors=[PALETTE[k % len(PALETTE)]]), static=True)
            rec.send_columns(entity(run, "whatif", "actions", f"a{a}", label), times,
                             rr.Scalars.columns(scalars=w.actions[k, :, a]))
    return {"name": run, "whatif": _fields(cols), "actions": real_action.shape[1], "at": w.at}


def _future(steps: np.ndarray, t_ns: np.ndarray, period_s: float) -> list:
    """Time columns of steps that may run past the recording's end (sim_time extrapolated by the sample period)."""
    last = np.minimum(steps, len(t_ns) - 1)
    dt = round(period_s * 1e9)
    return timelines(steps, t_ns[last] + (steps - last) * dt)


# --- blueprint ------------------------------------------------------------------------------------------------

def blueprint(layout: dict) -> rrb.Blueprint:
    """The default blueprint: per run a grid of signal plots (a window that follows the time cursor) beside the
    surprise panel (KL, threshold, alarms), the ground-truth and alarm lanes, the KL heat map, the spectrum images
    and the 3D view; counterfactuals as one plot per signal and the actions."""
    tabs = []
    for r in layout["runs"]:
        base = r["name"]
        if "whatif" in r:
            plots = [rrb.TimeSeriesView(origin=entity(base, "whatif", "signals", g, f), name=f)
                     for g, f in r["whatif"][:MAX_SERIES_VIEWS]]
            plots += [rrb.TimeSeriesView(origin=entity(base, "whatif", "actions", f"a{a}"), name=f"action {a}")
                      for a in range(r["actions"])]
            tabs.append(rrb.Grid(*plots, name=f"{base} what if (fork at step {r['at']})"))
            continue
        H, dt = r["horizon"], r["dt_s"]
        window = [rrb.VisibleTimeRange("step", start=rrb.TimeRangeBoundary.cursor_relative(seq=-8 * H),
                                       end=rrb.TimeRangeBoundary.cursor_relative(seq=2 * H)),
                  rrb.VisibleTimeRange("sim_time", start=rrb.TimeRangeBoundary.cursor_relative(seconds=-8 * H * dt),
                                       end=rrb.TimeRangeBoundary.cursor_relative(seconds=2 * H * dt))]
        plots = [rrb.TimeSeriesView(origin=entity(base, "signals", g, f), name=f, time_ranges=window)
                 for g, f in r["series"][:MAX_SERIES_VIEWS]]
        side = [rrb.TimeSeriesView(origin=entity(base), name="surprise: KL(posterior || prior)",
                                   contents=["$origin/kl/total", "$origin/kl/threshold", "$origin/alarms/threshold",
                                             "$origin/alarms/score"]),
                rrb.StateTimelineView(origin=entity(base), name="ground truth and alarms",
                                      contents=["$origin/events/**", "$origin/alarms/**"]),
                rrb.TensorView(origin=entity(base, "kl", "per_variable"), name="KL per latent variable",
                               slice_selection=rrb.TensorSliceSelection(width=1, height=0))]
        for g, f in r["images"]:
            side.append(rrb.Horizontal(*[rrb.TensorView(origin=entity(base, "images", g, f, kind), name=f"{f} {kind}",
                                                        slice_selection=rrb.TensorSliceSelection(width=1, height=0))
                                         for kind in ("real", "reconstructed")]))
        if r["world"]:
            side.append(rrb.Spatial3DView(origin=entity(base, "world"), name="bodies: real, imagined (ghosts)"))
        tabs.append(rrb.Horizontal(rrb.Grid(*plots, name="signals: real and imagined"),
                                   rrb.Vertical(*side, row_shares=[2, 1, 1] + [2] * (len(side) - 3)),
                                   column_shares=[3, 2], name=base))
    root = tabs[0] if len(tabs) == 1 else rrb.Tabs(*tabs)
    return rrb.Blueprint(root, rrb.TimePanel(state="expanded", timeline="step"),
                         rrb.SelectionPanel(state="collapsed"), rrb.BlueprintPanel(state="collapsed"))

