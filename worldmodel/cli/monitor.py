"""``worldmodel monitor``: score runs with a trained model as they arrive, raise calibrated alarms.

The filter is worldmodel/monitoring/filter.py, the scores worldmodel/monitoring/score.py, the calibration
worldmodel/monitoring/calibration.py, the runs as they arrive worldmodel/monitoring/stream.py. Outputs in ``--out
DIR``: ``alarms.json`` (every run: alarms, monitor events, ground truth), ``<run>.scores.csv`` (one line per step)
and a Rerun recording with the alarms (``--rrd``, worldmodel/rerun/alarms.py).
"""

from __future__ import annotations

import sys
from pathlib import Path

from plants.provenance import versions
from worldmodel import outputs, progress

from .args import (DEVICE_HELP, UsageError, checked, device, nonneg_float, nonneg_int, positive_float, positive_int,
                   usage_error)

# flag -> MonitorConfig field; None means "as stored with the calibration, else the default"
_FLAGS = {"samples": "samples", "floor": "floor", "terms": "terms", "combine": "combine", "smoothing": "smoothing",
          "alpha": "alpha", "shift_lambda": "shift_lambda",
          "cusum_k": "cusum_k", "innovation_k": "innovation_k",
          "false_alarm_rate": "false_alarm_rate", "false_alarms_per_day": "false_alarms_per_day",
          "held_out_confidence": "held_out_confidence", "held_out_hours": "held_out_hours",
          "warmup": "warmup", "merge_gap": "merge_gap", "min_duration": "min_duration", "seed": "seed"}
_rate = checked(float, lambda v: 0 < v < 1, "a rate within (0, 1), e.g. 0.01")
_alpha = checked(float, lambda v: 0 < v <= 1, "a weight within (0, 1]")
_confidence = checked(float, lambda v: 0 <= v < 1, "a probability within [0, 1), e.g. 0.8 (0: no margin)")


def add_monitor(sub) -> None:
    p = sub.add_parser(
        "monitor", help="monitor runs with a world model: KL and likelihood surprise, calibrated alarms",
        description="Filter each run step by step with a trained model and score its surprise: KL(posterior || "
                    "prior) and the predictive -log likelihood of every observation field under K prior samples, "
                    "combined, smoothed (EWMA or CUSUM) and compared with a threshold; beside it, the shift term "
                    "watches the running mean of the prediction residuals (a multivariate EWMA) for small offsets "
                    "that persist. An alarm episode: flagged steps (the smoothed score over the threshold, after "
                    "the warm-up), gaps of up to --merge-gap steps joined, spanning at least --min-duration steps; "
                    "it is false where it starts before a fault's onset. The threshold is calibrated so that alarm "
                    "episodes on normal operation occur at most --false-alarms-per-day times a day (default 1; "
                    "hours on the recordings' clock), or to a per-sample --false-alarm-rate, on held-out normal "
                    "recordings (--calibration-data) or else on fresh fault-free runs simulated from the metadata "
                    "of the model's plant (reactor recordings: --training-data, default the monitored ones; "
                    "--calibration-hours). It is stored in the checkpoint (key 'monitor') with the hours it rests "
                    "on, the episodes counted and the achieved rate's 95 % interval, made when missing or asked for "
                    "(--calibrate); one resting on too little data is refused. Times are the recordings' own "
                    "(seconds; the reactor's also in minutes). Writes OUT/alarms.json, OUT/<run>.scores.csv and a "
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
                   help="held-out normal recordings to calibrate on (their fault-free runs; the model's own "
                        "training recordings: their fault-free validation runs only)")
    p.add_argument("--training-data", nargs="+", type=Path, default=None, metavar="PATH",
                   help="without --calibration-data: the recordings the model was trained on, whose metadata gives "
                        "the plant configuration to simulate fault-free calibration runs of (default: the "
                        "monitored recordings'; reactor recordings only)")
    p.add_argument("--calibration-hours", type=positive_float, default=None, metavar="H",
                   help="hours of fault-free operation to simulate for calibration (default 200 / the target per "
                        "day: 200 h at 1 a day; 20 h for a per-sample rate)")
    p.add_argument("--allow-short-calibration", action="store_true",
                   help="use a threshold that rests on too little normal operation (its rate's upper 95 %% bound "
                        "above twice the target), with a warning, instead of refusing it")
    target = p.add_mutually_exclusive_group()
    target.add_argument("--false-alarms-per-day", type=positive_float, default=None, metavar="R",
                        help="target alarm episodes per day of normal operation (default 1)")
    target.add_argument("--false-alarm-rate", type=_rate, default=None,
                        help="instead: target share of normal samples flagged, e.g. 0.01")
    p.add_argument("--held-out-confidence", type=_confidence, default=None, metavar="P",
                   help="with a per-day target R: calibrate below R so that new normal operation (--held-out-hours) "
                        "stays within R a day with probability P, stated in the output and the checkpoint (default "
                        "0.8; 0: no margin)")
    p.add_argument("--held-out-hours", type=positive_float, default=None, metavar="H",
                   help="the new normal operation --held-out-confidence is for, hours (200/R)")
    p.add_argument("--smoothing", choices=("ewma", "cusum", "none"), default=None, help="default ewma")
    p.add_argument("--alpha", type=_alpha, default=None, help="EWMA weight of the newest step (0.2)")
    p.add_argument("--cusum-k", type=nonneg_float, default=None,
                   help="--smoothing cusum: its allowance, standard deviations (0.5)")
    p.add_argument("--terms", nargs="+", choices=("kl", "nll", "shift", "innovation", "parity"), default=None,
                   help="surprise terms (default all five): KL, predictive likelihood, the residuals' running mean, "
                        "each reading's one-step innovation tested by a CUSUM, and the same CUSUM on the residuals "
                        "of the relations between readings (found on the calibration runs)")
    p.add_argument("--innovation-k", type=nonneg_float, default=None,
                   help="the innovation term's CUSUM allowance, standard deviations of the innovation (0.5)")
    p.add_argument("--shift-lambda", type=_alpha, default=None,
                   help="EWMA weight of the newest residual in the shift term (0.1)")
    p.add_argument("--combine", choices=("max", "sum"), default=None,
                   help="terms -> score: the most surprising one (max, default) or their sum over sqrt(n)")
    p.add_argument("--samples", type=checked(int, lambda v: v >= 2, "an integer >= 2"), default=None,
                   help="prior samples per step K (16)")
    p.add_argument("--floor", type=positive_float, default=None, help="smallest predictive std, normalised (0.02)")
    p.add_argument("--warmup", type=nonneg_int, default=None, help="steps never flagged at a run's start (30)")
    p.add_argument("--merge-gap", type=nonneg_int, default=None, help="join alarms this few steps apart (10)")
    p.add_argument("--min-duration", type=positive_int, default=None,
                   help="steps an alarm episode spans at least, first to last flagged step (1)")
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


def _calibration(args, ckpt: Path, model, state: dict, files):
    """The calibration to monitor with (``monitoring.calibration.obtain``), its notes on stderr and, for a fresh
    one, what it rests on."""
    from plants.recording import find

    from worldmodel import checkpoint
    from worldmodel.monitoring import calibration as C

    if args.held_out_confidence and args.false_alarm_rate is not None:
        raise _usage("--held-out-confidence is a margin below a per-day target: give --false-alarms-per-day, or "
                     "leave it out with --false-alarm-rate")
    try:  # the flags given, else the stored calibration's settings, else the defaults
        cfg = C.monitor_config(C.stored_entry(state), {name: getattr(args, f, None) for f, name in _FLAGS.items()})
    except (TypeError, ValueError) as exc:
        raise _usage(str(exc)) from None
    def reference() -> list:  # only where fresh runs are simulated: the training recordings, else the monitored
        return list(find(args.training_data)) if args.training_data else [f for f in files if Path(f).is_file()]

    request = C.Request(args.calibrate, args.calibration_data, reference, args.calibration_hours,
                        args.allow_short_calibration)

    def say(kind: str, line: str) -> None:
        print(f"worldmodel monitor: {kind}: {line}", file=sys.stderr)

    def bar(total: int, desc: str, unit: str):
        return progress.bar(total=total, desc=desc, unit=unit, quiet=args.quiet)

    try:
        got = C.obtain(model, state, ckpt, cfg, request, versions(*checkpoint.VERSIONS), args.device, say, bar)
    except C.SourceError as exc:
        raise _usage(str(exc)) from None
    cal = got.calibration
    if got.fresh:
        fa = cal.false_alarms
        lo, hi = fa.per_day_ci
        target = (f"{cfg.false_alarms_per_day:g} false alarm(s) per day" if cfg.per_day else
                  f"a {cfg.false_alarm_rate:.2%} per-sample false-alarm rate ({cal.achieved_rate:.2%} there)")
        if fa.confidence is not None:
            target += (f", calibrated at {fa.calibrated_per_day:.3g} a day so that {fa.held_out_hours:.4g} h of new "
                       f"normal operation stay within it with probability {fa.confidence:g}")
        print(f"calibrated on {got.source} ({fa.hours:.4g} h of normal operation, {cal.steps} steps): threshold "
              f"{cal.threshold:.4g} for {target}; {fa.episodes} alarm episode(s) there, {fa.per_day:.3g} a day "
              f"(95 % interval {lo:.3g}-{hi:.3g}); stored in {ckpt}")
    return cal


def _check_outputs(args, files) -> None:
    """Before any work: OUT is a folder or can be made, --rrd a file that can be written, and (without
    --overwrite) no output of an earlier monitoring would be replaced."""
    from worldmodel.monitoring.stream import scores_path

    outputs.folder(args.out)
    rrd = outputs.file(args.rrd, "--rrd") if args.rrd is not None else args.out / "monitor.rrd"
    if args.overwrite:
        return
    earlier = [args.out / "alarms.json"]
    for f in files:  # a file's scores, or its segments' (<run>-segment-K.scores.csv) where it held several runs
        one = scores_path(args.out, f)
        earlier += [one, *sorted(one.parent.glob(one.name.removesuffix(".scores.csv") + "-segment-*.scores.csv"))]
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
    from plants.recording.base import check_magic

    from worldmodel.monitoring.outcomes import judge_run
    from worldmodel.monitoring.report import AlarmsReport
    from worldmodel.monitoring.runs import monitor_runs, to_monitor
    from worldmodel.monitoring.stream import ReadConfig
    from worldmodel.outputs import NoSpaceError
    from worldmodel.rerun.alarms import write_monitor
    from worldmodel import checkpoint
    from worldmodel.checkpoint import load_model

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
    runs = to_monitor(files, checkpoint.run_config(state, ckpt).data, args.follow, args.checkpoint)
    cal = _calibration(args, ckpt, model, state, files)
    args.out.mkdir(parents=True, exist_ok=True)
    report = AlarmsReport(args.out / "alarms.json", ckpt, state, cal, versions(*checkpoint.VERSIONS))

    done, rows, full = [], [], False
    bar = progress.bar(total=len(runs), desc="monitor", unit="run", quiet=args.quiet or args.follow)
    try:
        for run in monitor_runs(runs, model, cal, state["data"], args.out, read_cfg, args.device, report.save):
            done.append(run)
            rows.append(judge_run(run, cal.config.warmup))
            _print_run(run, rows[-1])
            bar.update(1)
    except NoSpaceError:
        full = True  # nothing more fits: the recording of the runs done is not tried
        raise
    finally:
        bar.close()
        if done and not full:
            rrd = args.rrd or args.out / "monitor.rrd"
            write_monitor(rrd, done, report.rerun_properties(), add=args.rrd is not None and rrd.exists())
    written = report.finish(rows)
    n_alarms = sum(len(r["alarms"]) for r in written["runs"])
    fa = written["scoring"]["false_alarms"]
    rate = "" if not fa["hours"] else (f"; {fa['episodes']} false alarm(s) in {fa['hours']:.3g} h of normal "
                                       f"operation ({fa['per_day']:.3g} a day, 95 % interval "
                                       f"{fa['per_day_ci'][0]:.3g}-{fa['per_day_ci'][1]:.3g})")
    print(f"wrote {args.out / 'alarms.json'}: {len(written['runs'])} run(s), {n_alarms} alarm(s), threshold "
          f"{cal.threshold:.4g}{rate}")
    return 0


def _print_run(run, judged: dict) -> None:
    from worldmodel.monitoring.clock import label

    s = run.summary()
    mins = run.minutes
    truth = ", ".join(f"{g['name']} at {label(g['t_s'], mins)}" for g in s["ground_truth"] if g.get("kind") == "fault")
    first = s["alarms"][0] if s["alarms"] else None
    where = f"first at {label(first['start_s'], mins)} ({', '.join(first['channels'])})" if first else "none"
    verdict = [f"false alarm at {label(t, mins)}" for t in judged["false_alarms_s"]]
    if judged["onset_s"] is not None:
        d = judged["delay_s"]
        verdict.insert(0, "missed" if d is None else f"detected after {label(d, mins)}")
    print(f"{s['name']}: {s['steps']} steps, {len(s['alarms'])} alarm(s), {where}"
          + (f"; faults: {truth}" if truth else "") + (f"; {'; '.join(verdict)}" if verdict else "")
          + (f"; {len(s['events'])} monitor event(s)" if s["events"] else ""))
    for e in s["events"]:
        print(f"worldmodel monitor: {s['name']}: {e['message']}", file=sys.stderr)
