"""The monitor's calibration of a trained model: on which runs, with which settings, and where it is kept.

A checkpoint holds at most one calibration, under the key ``"monitor"``: the :class:`~.score.Calibration` (its
settings, floors, standardisation and thresholds) with the versions that made it and ``kl_threshold``, the KL
(nats) that the calibration runs pass at the same false-alarm rate (the threshold line of a Rerun rollout; the
calibration's own ``threshold`` is on the smoothed monitor score, another scale). It is made on the validation runs
(as training split them) that have no fault events, and used again while its settings are the ones asked for.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .filter import MonitorConfig, trace_run
from .score import Calibration, calibrate
from .threshold import threshold

VERSIONS = ("worldmodel", "torch", "numpy", "python")
"""The packages whose versions (``plants.provenance.versions``) a calibration and the monitor's outputs record."""


def stored_entry(state: dict) -> dict | None:
    """The checkpoint's ``"monitor"`` entry, None where it holds none (or something that is not one)."""
    return state.get("monitor") if isinstance(state.get("monitor"), dict) else None


def monitor_config(stored: dict | None, overrides: dict) -> MonitorConfig:
    """The MonitorConfig asked for: ``overrides`` {field: value} where not None, else the settings of the stored
    calibration entry ``stored``, else the defaults. Raises TypeError or ValueError for settings that do not go."""
    base = dict(stored["config"]) if stored else MonitorConfig().to_dict()
    for name, value in overrides.items():
        if value is not None:
            base[name] = list(value) if isinstance(value, (list, tuple)) else value
    return MonitorConfig.from_dict(base)


def stored_calibration(state: dict, cfg: MonitorConfig, recalibrate: bool = False) -> tuple[Calibration | None, str]:
    """(the checkpoint's calibration, "") where it was made with ``cfg`` and ``recalibrate`` is not asked for;
    else (None, why not: one phrase)."""
    stored = stored_entry(state)
    if not stored or recalibrate:
        return None, "recalibration was asked for" if stored else "it holds no monitor calibration"
    try:
        cal = Calibration.from_dict(stored)
    except (KeyError, TypeError, ValueError):
        return None, "its calibration is unreadable"
    if cal.config == cfg:
        return cal, ""
    return None, "its stored calibration has other settings"


def normal_validation_runs(paths, state: dict):
    """The validation runs (as training split them) of ``paths`` that have no fault events, and warnings."""
    from worldmodel.config import run_config_from_dict
    from worldmodel.errors import CheckpointError, DataError
    from worldmodel.training.data import load, read_runs

    run_cfg = run_config_from_dict(state["config"])
    ds = load(paths, run_cfg.data, run_cfg.train.seq)
    if ds.describe() != state["data"]:
        raise CheckpointError("the calibration data's channels differ from the checkpoint's")
    faulted = {r.path for r in read_runs(paths, run_cfg.data) if any(e.get("kind") == "fault" for e in r.events)
               or r.metadata.get("faults")}
    normal = [e for e in ds.val if e.name not in faulted]
    if not normal:
        raise DataError(f"none of the {len(ds.val)} validation runs is free of faults: nothing to calibrate on")
    warnings = []
    mean = np.asarray(state.get("normalisation", {}).get("obs_mean", ds.obs_mean), dtype=np.float32)
    if not np.allclose(ds.obs_mean, mean, rtol=1e-4, atol=1e-6):
        warnings.append("the calibration data's training split is not the checkpoint's (other recordings?); "
                        "calibrating on its validation runs anyway")
    return normal, warnings


def calibrate_model(model, state: dict, episodes, cfg: MonitorConfig, device: str = "cpu", progress=None):
    """(calibration, KL threshold, traces): ``score.calibrate`` on the traces of normal episodes, and the KL
    threshold at the same false-alarm rate (after the same warm-up). progress: callable(runs done)."""
    traces = []
    for ep in episodes:
        traces.append(trace_run(model, ep.obs, ep.action, cfg, device))
        if progress:
            progress(1)
    cal = calibrate(traces, state["data"]["columns"], cfg, [ep.name for ep in episodes])
    kl_threshold = threshold([t.kl for t in traces], cfg.false_alarm_rate, cfg.warmup)
    return cal, kl_threshold, traces


def store_calibration(ckpt_path: Path, state: dict, cal: Calibration, versions: dict,
                      extra: dict | None = None) -> dict:
    """Write the calibration (with ``versions``, the packages that made it, and ``extra``) into the checkpoint
    under "monitor" (atomically); returns that entry."""
    from worldmodel.training import checkpoint

    entry = {**cal.to_dict(), "versions": versions, **(extra or {})}
    state["monitor"] = entry
    checkpoint.save(ckpt_path, {k: v for k, v in state.items() if k not in ("format", "version")})
    return entry
