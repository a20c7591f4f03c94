"""The monitor's calibration of a trained model: on which runs, with which settings, and where it is kept.

A checkpoint holds at most one calibration, under the key ``"monitor"``: the :class:`~.score.Calibration` (its
settings, floors, standardisation and thresholds, and what the thresholds rest on: hours of normal operation,
alarm episodes counted, the achieved rate per day with its 95 % interval) with the versions that made it and
``kl_threshold``, the KL (nats) that the calibration runs pass at the same per-sample rate (the threshold line of a
Rerun rollout; the calibration's own ``threshold`` is on the smoothed monitor score, another scale). A calibration
of another version (an older monitor's) is not used: the monitor calibrates again. It is made on normal
operation: held-out normal recordings (``normal_runs``), or fresh fault-free runs of the plant simulated from a
recording's metadata (``normal_runs.simulate_normal``); and used again while its settings are the ones asked for.

The policy, in one place (:func:`obtain`, what ``worldmodel monitor`` runs): the stored calibration where it was
made with the settings asked for and no recalibration is asked for; else a fresh one on the held-out normal
recordings given, else on fresh fault-free runs simulated from the first readable recording's metadata (the
model's training recordings, else the monitored ones): 200 h divided by the false alarms a day asked for (a
threshold for one a day rests well on 200 h), or 20 h for a per-sample target. A fresh threshold that rests on
too little normal operation (``episodes.enough_data``) is refused, not stored, unless a short calibration is
allowed.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from worldmodel.progress import bar as progress_bar

from . import episodes as E
from .batch import trace_runs
from .filter import MonitorConfig
from .score import CALIBRATION_VERSION, Calibration, fit_calibration
from .threshold import threshold

def stored_entry(state: dict) -> dict | None:
    """The checkpoint's ``"monitor"`` entry, None where it holds none (or something that is not one)."""
    return state.get("monitor") if isinstance(state.get("monitor"), dict) else None


def monitor_config(stored: dict | None, overrides: dict) -> MonitorConfig:
    """The MonitorConfig asked for: ``overrides`` {field: value} where not None, else the settings of the stored
    calibration entry ``stored`` (one of this version), else the defaults. A target given (per day or per sample)
    replaces the other. Raises TypeError or ValueError for settings that do not go."""
    current = stored is not None and stored.get("version") == CALIBRATION_VERSION
    base = dict(stored["config"]) if current else MonitorConfig().to_dict()
    for name, value in overrides.items():
        if value is not None:
            base[name] = list(value) if isinstance(value, (list, tuple)) else value
    if overrides.get("false_alarm_rate") is not None:
        base["false_alarms_per_day"] = None
        if overrides.get("held_out_confidence") is None:
            base["held_out_confidence"] = None  # a stored margin is for a per-day target
    elif overrides.get("false_alarms_per_day") is not None:
        base["false_alarm_rate"] = None
    return MonitorConfig.from_dict(base)


def stored_calibration(state: dict, cfg: MonitorConfig, recalibrate: bool = False) -> tuple[Calibration | None, str]:
    """(the checkpoint's calibration, "") where it was made with ``cfg`` and ``recalibrate`` is not asked for;
    else (None, why not: one phrase)."""
    stored = stored_entry(state)
    if not stored or recalibrate:
        return None, "recalibration was asked for" if stored else "it holds no monitor calibration"
    try:
        cal = Calibration.from_dict(stored)
    except ValueError as exc:
        return None, str(exc)
    except (KeyError, TypeError):
        return None, "its calibration is unreadable"
    if cal.config == cfg:
        return cal, ""
    return None, "its stored calibration has other settings"


def run_hours(episodes, warmup: int) -> list[float]:
    """Hours of normal operation after the warm-up of every episode (``data.loader.Episode``: its stamps and
    sample period, the recording's clock)."""
    out = []
    for ep in episodes:
        dt = ep.sample_period_s
        if dt is None:
            raise ValueError(f"{ep.name}: no sample period: its hours of operation are unknown")
        out.append(E.operation_hours(len(ep), dt, warmup, ep.t_ns))
    return out


def normal_runs(paths, state: dict):
    """(episodes, warnings): the runs of the recordings ``paths`` that have no fault events, as the checkpoint's
    channels read them; where ``paths`` are the model's own training recordings (their training split has the
    checkpoint's normalisation), only their validation runs, as training split them (the model fit the others)."""
    from worldmodel.config import run_config_from_dict
    from worldmodel.errors import CheckpointError, DataError
    from worldmodel.data.loader import load, read_runs

    run_cfg = run_config_from_dict(state["config"])
    ds = load(paths, run_cfg.data, run_cfg.train.seq)
    if ds.describe() != state["data"]:
        raise CheckpointError("the calibration data's channels differ from the checkpoint's")
    faulted = {r.path for r in read_runs(paths, run_cfg.data) if any(e.get("kind") == "fault" for e in r.events)
               or r.metadata.get("faults")}
    mean = np.asarray(state.get("normalisation", {}).get("obs_mean", np.full_like(ds.obs_mean, np.nan)),
                      dtype=np.float32)
    training = mean.shape == ds.obs_mean.shape and np.allclose(ds.obs_mean, mean, rtol=1e-4, atol=1e-6)
    pool = ds.val if training else ds.train + ds.val
    normal = [e for e in pool if e.name not in faulted]
    warnings = list(ds.warnings)  # a truncated file, a damaged span left out, runs too short
    if training:
        warnings.append(f"the calibration data are the model's training recordings: calibrating on their "
                        f"{len(normal)} fault-free validation runs only")
    if not normal:
        raise DataError(f"none of the {len(pool)} calibration runs is free of faults: nothing to calibrate on")
    return normal, warnings


def simulated_runs(metadata: dict, hours: float, state: dict, warmup: int = 0, workers: int = 1, progress=None):
    """Episodes of fresh fault-free runs of the plant of a recording's ``metadata`` (``normal_runs``), at least
    ``hours`` hours after their warm-ups, read as the checkpoint's channels; simulated into a temporary folder
    that is removed."""
    import tempfile

    from worldmodel.config import run_config_from_dict
    from worldmodel.errors import CheckpointError
    from worldmodel.data.loader import load
    from . import normal_runs as N

    run_cfg = run_config_from_dict(state["config"])
    with tempfile.TemporaryDirectory(prefix="worldmodel-calibration-") as tmp:
        paths = N.simulate_normal(metadata, hours, Path(tmp) / "runs", workers, progress, warmup)
        ds = load(paths, run_cfg.data, 1, cache=False)
    if ds.describe() != state["data"]:
        raise CheckpointError("the simulated calibration runs' channels differ from the checkpoint's (the "
                              "recording whose metadata they come from is not of the model's plant)")
    return ds.train + ds.val


def calibrate_model(model, state: dict, episodes, cfg: MonitorConfig, device: str = "cpu", progress=None,
                    hours: list[float] | None = None):
    """(calibration, KL threshold, traces): ``score.fit_calibration`` on the traces of normal episodes (filtered in
    batches, ``batch.trace_runs``), their hours of operation from their clocks unless given, and the KL threshold
    at the calibration's per-sample rate (after the same warm-up). progress: callable(runs done)."""
    traces = trace_runs(model, [(ep.obs, ep.action) for ep in episodes], cfg, device, progress=progress)
    if hours is None:
        hours = run_hours(episodes, cfg.warmup)
    cal = fit_calibration(traces, state["data"]["columns"], cfg, [ep.name for ep in episodes], hours)
    rate = cfg.false_alarm_rate if cfg.false_alarm_rate is not None else min(cal.achieved_rate, 0.5)
    kl_threshold = threshold([t.kl for t in traces], rate, cfg.warmup)
    return cal, kl_threshold, traces


def store_calibration(ckpt_path: Path, state: dict, cal: Calibration, versions: dict,
                      extra: dict | None = None) -> dict:
    """Write the calibration (with ``versions``, the packages that made it, and ``extra``) into the checkpoint
    under "monitor" (atomically); returns that entry."""
    from worldmodel import checkpoint

    entry = {**cal.to_dict(), "versions": versions, **(extra or {})}
    state["monitor"] = entry
    checkpoint.save(ckpt_path, {k: v for k, v in state.items() if k not in ("format", "version")})
    return entry


class SourceError(ValueError):
    """No runs to calibrate on can be had from what was given (the message says what to pass instead)."""


@dataclass(frozen=True)
class Request:
    """What to calibrate on when the stored calibration will not do (``worldmodel monitor``'s flags)."""

    recalibrate: bool = False
    """Calibrate again even where the stored calibration has the settings asked for."""
    calibration_data: list | None = None
    """Held-out normal recordings (files or folders) to calibrate on; None: simulate fresh normal runs."""
    reference: Callable[[], list] = list
    """The recordings whose plant metadata fresh runs are simulated from (the first readable one), asked for only
    where runs are simulated."""
    hours: float | None = None
    """Hours of normal operation to simulate; None: 200 h divided by the false alarms a day asked for (20 h for a
    per-sample target)."""
    allow_short: bool = False
    """Use (and store) a threshold that rests on too little normal operation, with a warning."""


@dataclass
class Obtained:
    """The calibration :func:`obtain` gives, and where it comes from."""

    calibration: Calibration
    source: str | None = None
    """What a fresh calibration rests on ("N fresh fault-free runs simulated from F's metadata"); None: the
    stored one is used."""

    @property
    def fresh(self) -> bool:
        return self.source is not None


def _no_bar(total: int, desc: str, unit: str):
    return progress_bar(total=total, desc=desc, unit=unit, quiet=True)


def short_message(cal: Calibration, ckpt: Path, used: bool = False) -> str:
    """The line about a threshold that rests on too little normal operation, with what to do (``used``: that it
    is used all the same)."""
    fa = cal.false_alarms
    need = E.hours_needed(fa.target_per_day)
    return (f"{ckpt}: the monitor's threshold rests on {fa.hours:.3g} h of normal operation ({fa.episodes} "
            f"alarm episodes): the rate's upper 95 % bound, {fa.per_day_ci[1]:.3g} a day, is above twice the "
            f"target {fa.target_per_day:g} a day; pass --calibration-hours {math.ceil(need)} or more (or "
            f"--calibration-data with more normal recordings)" + ("; used all the same" if used else
                                                                    ", or --allow-short-calibration to use it anyway"))


def simulated_for(request: Request, ckpt: Path, cfg: MonitorConfig, state: dict, why: str, bar=None):
    """(episodes, what they are): fresh fault-free runs of the plant of the first readable recording of
    ``request.reference``. SourceError where none of them is a recording whose plant this project simulates;
    DataError where its plant cannot give runs of the hours asked for. bar(total, desc, unit): a progress bar
    (update, close); None: none shown."""
    from plants.recording import RecordingError
    from plants.recording.own.peek import peek

    from worldmodel.errors import DataError
    from . import normal_runs as N

    meta, path = None, None
    for f in request.reference():
        try:
            meta, path = peek(f).metadata, f
            break
        except (RecordingError, OSError):
            continue
    if meta is None:
        raise SourceError(f"{ckpt}: {why}; pass --calibration-data with held-out normal recordings (or "
                          f"--training-data with the reactor recordings the model was trained on)")
    not_here = N.why_not(meta)
    if not_here:
        raise SourceError(f"{path}: {not_here}: pass --calibration-data with held-out normal recordings to "
                          f"calibrate on")
    hours = request.hours or (200.0 / cfg.false_alarms_per_day if cfg.per_day else 20.0)
    try:
        runs = N.runs_for(meta, hours, cfg.warmup)
    except ValueError as exc:
        raise DataError(f"{path}: {exc}") from None
    progress = (bar or _no_bar)(runs, "simulate", "run")
    episodes = simulated_runs(meta, hours, state, cfg.warmup, progress=progress.update)
    progress.close()
    return episodes, f"{len(episodes)} fresh fault-free runs simulated from {path}'s metadata"


def obtain(model, state: dict, ckpt: Path, cfg: MonitorConfig, request: Request, versions: dict,
           device: str = "cpu", say: Callable[[str, str], None] | None = None, bar=None) -> Obtained:
    """The calibration to monitor with, by the policy of the module docstring; a fresh one is stored in the
    checkpoint at ``ckpt`` (with ``versions`` and its KL threshold). say(kind, line): the notes and warnings
    ("note", "warning"); bar(total, desc, unit): a progress bar (update, close); None: none shown. Raises SourceError
    (nothing to calibrate on from what was given) and DataError (a short calibration not allowed: not stored)."""
    from worldmodel.errors import DataError

    say = say or (lambda kind, line: None)
    cal, why = stored_calibration(state, cfg, recalibrate=request.recalibrate)
    if cal is not None:
        if cal.false_alarms is not None and cal.false_alarms.enough is False:
            say("warning", short_message(cal, ckpt, used=True))
        return Obtained(cal)
    if stored_entry(state) and not request.recalibrate:
        say("note", f"{ckpt}: {why}: calibrating again")
    if request.calibration_data is not None:
        episodes, warnings = normal_runs(request.calibration_data, state)
        source = f"{len(episodes)} held-out normal runs"
    else:
        (episodes, source), warnings = simulated_for(request, ckpt, cfg, state, why, bar), []
    for w in warnings:
        say("warning", w)
    progress = (bar or _no_bar)(len(episodes), "calibrate", "run")
    cal, kl_threshold, _ = calibrate_model(model, state, episodes, cfg, device, progress.update)
    progress.close()
    fa = cal.false_alarms
    if fa is not None and fa.enough is False:
        if not request.allow_short:
            raise DataError(f"{short_message(cal, ckpt)}; the calibration was not stored")
        say("warning", short_message(cal, ckpt, used=True))
    if fa is not None and cfg.held_out_confidence is not None and fa.confidence is None:
        say("warning", f"{ckpt}: {fa.hours:.3g} h of calibration cannot promise {cfg.margin_hours():.4g} new hours "
                       f"within {cfg.false_alarms_per_day:g} false alarm(s) a day with probability "
                       f"{cfg.held_out_confidence:g}: calibrated at {cfg.false_alarms_per_day:g} a day itself, no "
                       f"margin (calibrate on more hours, or --held-out-confidence 0 to say so)")
    store_calibration(ckpt, state, cal, versions, {"kl_threshold": kl_threshold})
    return Obtained(cal, source)
