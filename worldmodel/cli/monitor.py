"""``worldmodel monitor``: score runs with a trained model as they arrive, raise calibrated alarms.

The filter is worldmodel/monitoring/filter.py, the scores worldmodel/monitoring/score.py, the calibration
worldmodel/monitoring/calibration.py, the runs as they arrive worldmodel/monitoring/stream.py. Outputs in ``--out
DIR``: ``alarms.json`` (every run: alarms, monitor events, ground truth), ``<run>.scores.csv`` (one line per step)
and a Rerun recording with the alarms (``--rrd``, worldmodel/rerun/alarms.py).
"""

from __future__ import annotations

import sys
from pathlib import Path

from plants.files import write_json
from plants.provenance import versions
from worldmodel import outputs, progress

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
                    "Rerun recording of the alarms; the outputs of an earlier monitoring in OUT are refused unless "
                    "--overwrite. With --follow, DATA is one file that may still be being written "
                    "(or not exist yet): new samples are scored as they arrive, and the outputs are updated after "
                    "every poll. A recording of which not one step can be scored is an error (exit 1).")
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
    p.add_argument("--overwrite", action="store_true",
                   help="replace the outputs of an earlier monitoring in OUT (alarms.json, the runs' scores.csv, "
                        "OUT/monitor.rrd); without it they are refused")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _usage(message: str) -> UsageError:
    return usage_error("monitor", message)


def _calibration(args, ckpt: Path, model, state: dict):
    from worldmodel.monitoring import calibration as C

    try:  # the flags given, else the stored calibration's settings, else the defaults
        cfg = C.monitor_config(C.stored_entry(state), {name: getattr(args, f, None) for f, name in _FLAGS.items()})
    except (TypeError, ValueError) as exc:
        raise _usage(str(exc)) from None
    cal, why = C.stored_calibration(state, cfg, recalibrate=args.calibrate)
    if cal is not None:
        return cal
    if args.calibration_data is None:
        raise _usage(f"{ckpt}: {why}; pass --calibration-data with the recordings the model was trained on")
    episodes, warnings = C.normal_validation_runs(args.calibration_data, state)
    for w in warnings:
        print(f"worldmodel monitor: warning: {w}", file=sys.stderr)
    bar = progress.bar(total=len(episodes), desc="calibrate", unit="run", quiet=args.quiet)
    cal, kl_threshold, _ = C.calibrate_model(model, state, episodes, cfg, args.device, bar.update)
    bar.close()
    C.store_calibration(ckpt, state, cal, versions(*C.VERSIONS), {"kl_threshold": kl_threshold})
    print(f"calibrated on {len(episodes)} normal validation runs ({cal.steps} steps): threshold {cal.threshold:.4g} "
          f"for a {cfg.false_alarm_rate:.2%} false-alarm rate ({cal.achieved_rate:.2%} there); stored in {ckpt}")
    return cal


def _check_outputs(args, files) -> None:
    """Before any work: OUT is a folder or can be made, --rrd a file that can be written, and (without
    --overwrite) no output of an earlier monitoring would be replaced."""
    from worldmodel.monitoring.stream import scores_path

    outputs.folder(args.out)
    rrd = outputs.file(args.rrd, "--rrd") if args.rrd is not None else args.out / "monitor.rrd"
    if args.overwrite:
        return
    earlier = [args.out / "alarms.json", *(scores_path(args.out, f) for f in files)]
    if args.rrd is None:  # an --rrd that exists gets the alarms added
        earlier.append(rrd)
    there = [p for p in earlier if p.exists()]
    if there:
        more = f" (and {len(there) - 1} more)" if len(there) > 1 else ""
        raise FileExistsError(f"{there[0]} exists{more}: pass --overwrite to replace an earlier monitoring's "
                              f"outputs, or choose another --out")


def cmd_monitor(args) -> int:
    from plants.lock import hold

    with hold(args.out):
        return _monitor(args)


def _monitor(args) -> int:
    from plants.recording import find
    from plants.recording.reader import check_magic

    from worldmodel.monitoring import calibration as C
    from worldmodel.monitoring.stream import ReadConfig, monitor_runs
    from worldmodel.outputs import NoSpaceError
    from worldmodel.rerun.alarms import write_monitor
    from worldmodel.training import checkpoint
    from worldmodel.training.trainer import load_model

    if args.follow and len(args.data) != 1:
        raise _usage("--follow takes exactly one DATA file")
    if args.follow and args.data[0].is_dir():
        raise _usage(f"--follow takes one file, not a folder ({args.data[0]})")
    files = args.data if args.follow else find(args.data)
    _check_outputs(args, files)
    for f in [] if args.follow else files:  # before the model loads: a file that is not MCAP is one line at once
        if Path(f).is_file():
            check_magic(f)
    read_cfg = ReadConfig(args.follow, args.poll_seconds, args.idle_timeout, args.stall_steps, args.stall_seconds)
    ckpt = checkpoint.resolve(args.checkpoint)
    model, state = load_model(ckpt, args.device)
    runs = _runs(args, files, checkpoint.run_config(state, ckpt).data)
    cal = _calibration(args, ckpt, model, state)
    args.out.mkdir(parents=True, exist_ok=True)
    report = {"checkpoint": str(ckpt), "checkpoint_step": int(state.get("step", -1)), "threshold": cal.threshold,
              "config": cal.config.to_dict(), "calibration": {"runs": cal.runs, "steps": cal.steps,
                                                              "achieved_rate": cal.achieved_rate},
              "versions": versions(*C.VERSIONS), "runs": []}

    def save(summaries) -> None:
        report["runs"] = list(summaries)
        with outputs.writing(args.out / "alarms.json"):
            write_json(args.out / "alarms.json", report)

    done, full = [], False
    bar = progress.bar(total=len(runs), desc="monitor", unit="run", quiet=args.quiet or args.follow)
    try:
        for run in monitor_runs(runs, model, cal, state["data"], args.out, read_cfg, args.device, save):
            done.append(run)
            _print_run(run)
            bar.update(1)
    except NoSpaceError:
        full = True  # nothing more fits: the recording of the runs done is not tried
        raise
    finally:
        bar.close()
        if done and not full:
            rrd = args.rrd or args.out / "monitor.rrd"
            props = {"command": "monitor", "checkpoint": report["checkpoint"], "threshold": report["threshold"],
                     "config": report["config"], "versions": report["versions"]}
            write_monitor(rrd, done, props, add=args.rrd is not None and rrd.exists())
    n_alarms = sum(len(r["alarms"]) for r in report["runs"])
    print(f"wrote {args.out / 'alarms.json'}: {len(report['runs'])} run(s), {n_alarms} alarm(s), threshold "
          f"{cal.threshold:.4g}")
    return 0


def _runs(args, files, data_cfg) -> list:
    """What to monitor: the files, or, where the model was trained on files read by field path (its DataConfig
    has field paths or a clock), their aligned runs read whole (``training.data.read_runs``)."""
    from plants.recording.resample import is_field_path
    from worldmodel.training.data import read_runs, source_of

    by_path = data_cfg.rate_hz is not None or any(is_field_path(n) for n in (*data_cfg.obs, *data_cfg.action))
    if args.follow:
        if by_path:  # followed as it grows, aligned by the stored field paths and clock, a run per segment
            from plants.recording.resample import Source
            from worldmodel.errors import DataError
            from worldmodel.monitoring.follow_segments import FieldPathFile

            if data_cfg.rate_hz is None:
                raise DataError(f"{args.checkpoint}: the model stores no clock rate for its field paths; monitor the "
                                f"finished file without --follow")
            try:
                source = Source(tuple(data_cfg.obs), tuple(data_cfg.action), data_cfg.rate_hz, data_cfg.gap_periods)
            except ValueError as exc:
                raise DataError(f"{args.checkpoint}: {exc}") from None
            return [FieldPathFile(Path(files[0]), source)]
        return files
    if not by_path and source_of(files, data_cfg) is None:
        return files
    return read_runs(files, data_cfg)


def _print_run(run) -> None:
    s = run.summary()
    truth = ", ".join(f"{g['name']} at {g['t_min']:.1f} min" for g in s["ground_truth"] if g.get("kind") == "fault")
    first = s["alarms"][0] if s["alarms"] else None
    where = f"first at {first['start_min']:.1f} min ({', '.join(first['channels'])})" if first else "none"
    print(f"{s['name']}: {s['steps']} steps, {len(s['alarms'])} alarm(s), {where}"
          + (f"; faults: {truth}" if truth else "") + (f"; {len(s['events'])} monitor event(s)" if s["events"] else ""))
    for e in s["events"]:
        print(f"worldmodel monitor: {s['name']}: {e['message']}", file=sys.stderr)
