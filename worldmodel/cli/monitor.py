"""``worldmodel monitor``: score runs with a trained model as they arrive, raise calibrated alarms.

The filter is worldmodel/monitoring/filter.py, the scores and the calibration worldmodel/monitoring/score.py; following a
file that is still being written is plants/recording/follow.py. Outputs in ``--out DIR``: ``alarms.json`` (every run: alarms, monitor events, ground
truth), ``<run>.scores.csv`` (one line per step) and a Rerun recording with the alarms (``--rrd``).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from plants import provenance
from plants.files import write_json
from .args import (DEVICE_HELP, UsageError, checked, device, nonneg_float, nonneg_int, positive_float, positive_int,
                   usage_error)

# flag -> MonitorConfig field; None means "as stored with the calibration, else the default"
_FLAGS = {"samples": "samples", "floor": "floor", "terms": "terms", "combine": "combine", "smoothing": "smoothing",
          "alpha": "alpha", "shift_lambda": "shift_lambda",
          "cusum_k": "cusum_k", "false_alarm_rate": "false_alarm_rate", "warmup": "warmup",
          "merge_gap": "merge_gap", "seed": "seed"}
_rate = checked(float, lambda v: 0 < v < 1, "a rate within (0, 1), e.g. 0.01")
_alpha = checked(float, lambda v: 0 < v <= 1, "a weight within (0, 1]")


def add_monitor(sub) -> None:
    p = sub.add_parser(
        "monitor", help="monitor runs with a world model: KL and likelihood surprise, calibrated alarms",
        description="Filter each run step by step with a trained model and score its surprise: KL(posterior || "
                    "prior) and the predictive -log likelihood of every observation field under K prior samples, "
                    "combined, smoothed (EWMA or CUSUM) and compared with a threshold calibrated on the normal "
                    "validation runs to a target false-alarm rate; beside it, the shift term watches the running "
                    "mean of the prediction residuals (a multivariate EWMA) for small offsets that persist. The "
                    "calibration is stored in the checkpoint (key 'monitor'); it is made when missing or asked for "
                    "(--calibrate), from --calibration-data. Writes OUT/alarms.json, OUT/<run>.scores.csv and a "
                    "Rerun recording of the alarms. With --follow, DATA is one file that may still be being written "
                    "(or not exist yet): new samples are scored as they arrive, and the outputs are updated after "
                    "every poll.")
    p.add_argument("checkpoint", type=Path, help="checkpoint.pt, or the run folder that holds it")
    p.add_argument("data", nargs="+", type=Path, help="recordings to monitor (.mcap files or folders)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--follow", action="store_true", help="DATA is one growing file: score it as it is written")
    p.add_argument("--calibrate", action="store_true", help="calibrate again even if the checkpoint holds one")
    p.add_argument("--calibration-data", nargs="+", type=Path, default=None, metavar="PATH",
                   help="the recordings the model was trained on: calibration uses their fault-free validation runs")
    p.add_argument("--false-alarm-rate", type=_rate, default=None, help="target false-alarm rate (default 0.01)")
    p.add_argument("--smoothing", choices=("ewma", "cusum", "none"), default=None, help="default ewma")
    p.add_argument("--alpha", type=_alpha, default=None, help="EWMA weight of the newest step (0.2)")
    p.add_argument("--cusum-k", type=nonneg_float, default=None, help="CUSUM allowance, standard deviations (0.5)")
    p.add_argument("--terms", nargs="+", choices=("kl", "nll", "shift"), default=None,
                   help="surprise terms (kl nll shift): KL, predictive likelihood, the residuals' running mean")
    p.add_argument("--shift-lambda", type=_alpha, default=None,
                   help="EWMA weight of the newest residual in the shift term (0.1)")
    p.add_argument("--combine", choices=("max", "sum"), default=None,
                   help="terms -> score: the most surprising one (max, default) or their sum over sqrt(n)")
    p.add_argument("--samples", type=checked(int, lambda v: v >= 2, "an integer >= 2"), default=None,
                   help="prior samples per step K (16)")
    p.add_argument("--floor", type=positive_float, default=None, help="smallest predictive std, normalised (0.02)")
    p.add_argument("--warmup", type=nonneg_int, default=None, help="steps never flagged at a run's start (30)")
    p.add_argument("--merge-gap", type=nonneg_int, default=None, help="join alarms this few steps apart (10)")
    p.add_argument("--seed", type=nonneg_int, default=None, help="seed of the prior samples (0)")
    p.add_argument("--rrd", type=Path, default=None,
                   help="Rerun recording for the alarms: an existing rollout recording (from 'worldmodel "
                        "rollout') gets them added, another name is created (default OUT/monitor.rrd)")
    p.add_argument("--poll-seconds", type=positive_float, default=0.5, help="--follow: seconds between reads")
    p.add_argument("--idle-timeout", type=positive_float, default=60.0,
                   help="--follow: stop after this many seconds without new bytes (default 60)")
    p.add_argument("--stall-steps", type=positive_int, default=20,
                   help="a channel this many samples behind the others (and silent for --stall-seconds) has "
                        "stopped: go on without it (default 20)")
    p.add_argument("--stall-seconds", type=nonneg_float, default=5.0, help="see --stall-steps (default 5)")
    p.add_argument("--device", type=device, default="cpu", help=DEVICE_HELP)
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _usage(message: str) -> UsageError:
    return usage_error("monitor", message)


def monitor_config(args, stored: dict | None):
    """The MonitorConfig the flags ask for: flags given, else the stored calibration's settings, else defaults."""
    from worldmodel.monitoring.filter import MonitorConfig

    base = dict(stored["config"]) if stored else MonitorConfig().to_dict()
    for flag, name in _FLAGS.items():
        value = getattr(args, flag, None)
        if value is not None:
            base[name] = list(value) if isinstance(value, (list, tuple)) else value
    try:
        return MonitorConfig.from_dict(base)
    except (TypeError, ValueError) as exc:
        raise _usage(str(exc)) from None


def normal_validation_runs(paths, state: dict):
    """The validation runs (as training split them) of ``paths`` that have no fault events, and warnings."""
    from plants.recording import read_many

    from worldmodel.config import run_config_from_dict
    from worldmodel.training.data import load
    from worldmodel.errors import CheckpointError, DataError

    run_cfg = run_config_from_dict(state["config"])
    ds = load(paths, run_cfg.data, run_cfg.train.seq)
    if ds.describe() != state["data"]:
        raise CheckpointError("the calibration data's channels differ from the checkpoint's")
    faulted = {r.path for r in read_many(paths) if any(e.get("kind") == "fault" for e in r.events)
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


def store_calibration(ckpt_path: Path, state: dict, cal, extra: dict | None = None) -> dict:
    """Write the calibration into the checkpoint under "monitor" (atomically); returns that dict."""
    from worldmodel.training import checkpoint

    entry = {**cal.to_dict(), "versions": versions(), **(extra or {})}
    state["monitor"] = entry
    checkpoint.save(ckpt_path, {k: v for k, v in state.items() if k not in ("format", "version")})
    return entry


def versions() -> dict:
    return provenance.versions("worldmodel", "torch", "numpy", "python")


def calibrate_model(model, state: dict, episodes, cfg, device: str = "cpu", progress=None):
    """Calibration (see monitor_score.calibrate) on normal episodes, plus the KL threshold at the same rate."""
    from worldmodel.monitoring.filter import trace_run
    from worldmodel.monitoring.score import calibrate

    traces = []
    for ep in episodes:
        traces.append(trace_run(model, ep.obs, ep.action, cfg, device))
        if progress:
            progress(1)
    cal = calibrate(traces, state["data"]["columns"], cfg, [ep.name for ep in episodes])
    kl = np.concatenate([t.kl[cfg.warmup:] for t in traces])
    kl_threshold = float(np.quantile(kl, 1 - cfg.false_alarm_rate, method="higher"))
    return cal, kl_threshold, traces


def _calibration(args, ckpt: Path, model, state: dict):
    from worldmodel.monitoring.score import Calibration

    stored = state.get("monitor") if isinstance(state.get("monitor"), dict) else None
    cfg = monitor_config(args, stored)
    if stored and not args.calibrate:
        try:
            cal = Calibration.from_dict(stored)
        except (KeyError, TypeError, ValueError):
            cal = None
        if cal is not None and cal.config == cfg:
            return cal
        why = "its stored calibration has other settings" if cal is not None else "its calibration is unreadable"
    else:
        why = "recalibration was asked for" if stored else "it holds no monitor calibration"
    if args.calibration_data is None:
        raise _usage(f"{ckpt}: {why}; pass --calibration-data with the recordings the model was trained on")
    episodes, warnings = normal_validation_runs(args.calibration_data, state)
    for w in warnings:
        print(f"worldmodel monitor: warning: {w}", file=sys.stderr)
    bar = _bar(len(episodes), "calibrate", args.quiet)
    cal, kl_threshold, _ = calibrate_model(model, state, episodes, cfg, args.device, bar.update)
    bar.close()
    store_calibration(ckpt, state, cal, {"kl_threshold": kl_threshold})
    print(f"calibrated on {len(episodes)} normal validation runs ({cal.steps} steps): threshold {cal.threshold:.4g} "
          f"for a {cfg.false_alarm_rate:.2%} false-alarm rate ({cal.achieved_rate:.2%} there); stored in {ckpt}")
    return cal


def _bar(total, desc: str, quiet: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="run", disable=quiet, file=sys.stderr, dynamic_ncols=True, delay=1.0)


def cmd_monitor(args) -> int:
    from plants.recording import RecordingError, find
    from plants.recording.reader import MAGIC

    from worldmodel.monitoring.stream import RunMonitor
    from worldmodel.training import checkpoint
    from worldmodel.training.trainer import load_model

    if args.follow and len(args.data) != 1:
        raise _usage("--follow takes exactly one DATA file")
    if args.follow and args.data[0].is_dir():
        raise _usage(f"--follow takes one file, not a folder ({args.data[0]})")
    if args.out.exists() and not args.out.is_dir():
        raise FileExistsError(f"{args.out} exists and is not a folder")
    files = args.data if args.follow else find(args.data)
    for f in [] if args.follow else files:  # before the model loads: a file that is not MCAP is one line at once
        if Path(f).is_file():
            with open(f, "rb") as fh:
                if fh.read(len(MAGIC)) != MAGIC:
                    raise RecordingError(f"{f}: not an MCAP file (it does not start with the MCAP magic bytes)")
    ckpt = checkpoint.resolve(args.checkpoint)
    model, state = load_model(ckpt, args.device)
    cal = _calibration(args, ckpt, model, state)
    args.out.mkdir(parents=True, exist_ok=True)
    report = {"checkpoint": str(ckpt), "checkpoint_step": int(state.get("step", -1)), "threshold": cal.threshold,
              "config": cal.config.to_dict(), "calibration": {"runs": cal.runs, "steps": cal.steps,
                                                              "achieved_rate": cal.achieved_rate},
              "versions": versions(), "runs": []}
    rrd_runs = []
    bar = _bar(len(files), "monitor", args.quiet or args.follow)
    try:
        for path in files:
            run = RunMonitor(path, model, cal, state["data"], args.device, args.stall_steps, args.stall_seconds,
                             csv_path=args.out / f"{Path(path).name.removesuffix('.mcap')}.scores.csv")
            report["runs"].append(run.summary())
            try:
                if args.follow:
                    _follow(run, args, report)
                else:
                    run.read_finished()
            finally:
                report["runs"][-1] = run.summary()
                write_json(args.out / "alarms.json", report)
                run.close()
            rrd_runs.append(run)
            _print_run(run)
            bar.update(1)
    finally:
        bar.close()
        if rrd_runs:
            _write_rrd(args, rrd_runs, report)
    n_alarms = sum(len(r["alarms"]) for r in report["runs"])
    print(f"wrote {args.out / 'alarms.json'}: {len(report['runs'])} run(s), {n_alarms} alarm(s), threshold "
          f"{cal.threshold:.4g}")
    return 0


def _follow(run, args, report) -> None:
    last_bytes = time.monotonic()
    while True:
        got, steps = run.poll()
        if got.new_bytes:
            last_bytes = time.monotonic()
        if steps or got.events or got.problems:
            report["runs"][-1] = run.summary()
            write_json(args.out / "alarms.json", report)
        if run.done:
            return
        if time.monotonic() - last_bytes > args.idle_timeout:
            run.stop(f"no new data for {args.idle_timeout:g} s")
            return
        time.sleep(args.poll_seconds)


def _print_run(run) -> None:
    s = run.summary()
    truth = ", ".join(f"{g['name']} at {g['t_min']:.1f} min" for g in s["ground_truth"] if g.get("kind") == "fault")
    first = s["alarms"][0] if s["alarms"] else None
    where = f"first at {first['start_min']:.1f} min ({', '.join(first['channels'])})" if first else "none"
    print(f"{s['name']}: {s['steps']} steps, {len(s['alarms'])} alarm(s), {where}"
          + (f"; faults: {truth}" if truth else "") + (f"; {len(s['events'])} monitor event(s)" if s["events"] else ""))
    for e in s["events"]:
        print(f"worldmodel monitor: {s['name']}: {e['message']}", file=sys.stderr)


def _write_rrd(args, runs, report) -> None:
    """Alarms, score and threshold of every run into a Rerun recording, where the rollout writer exists."""
    try:
        from worldmodel.rerun import writer as rerun_writer
    except ImportError:
        return
    if not hasattr(rerun_writer, "log_alarms"):
        return
    path = args.rrd or args.out / "monitor.rrd"
    if path.exists() and args.rrd is not None:
        for r in runs:
            rerun_writer.log_alarms(path, r.summary()["alarms"], r.threshold_series(), run=r.name,
                                    score_series=r.series("smoothed"))
        return
    props = {"command": "monitor", "checkpoint": report["checkpoint"], "threshold": report["threshold"],
             "config": report["config"], "versions": report["versions"]}
    with rerun_writer.recording(path, props) as (rec, layout):
        for r in runs:
            rerun_writer.log_alarms(rec, r.summary()["alarms"], r.threshold_series(), run=r.name,
                                    score_series=r.series("smoothed"))
            layout["runs"].append({"name": r.name, "series": [], "images": [], "world": False, "horizon": 1,
                                   "dt_s": r.dt_s})

