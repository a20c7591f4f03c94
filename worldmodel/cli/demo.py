"""``worldmodel demo``: the whole pipeline as far as it exists, on small defaults.

Simulate a reactor campaign with faults, describe it, train a small world model on it and print its validation
figures. Everything goes under ``recordings/`` (the demo replaces its own earlier output).
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

from .args import nonneg_int, positive_float, positive_int


def add_demo(sub) -> None:
    p = sub.add_parser("demo", help="run the whole pipeline on small defaults",
                       description="Simulate a small reactor campaign with faults into recordings/demo, describe "
                                   "it, train a small world model on it (recordings/demo-model), evaluate it against "
                                   "persistence and ARX on the held-out runs (recordings/demo-model/evaluation), "
                                   "write its rollout of one held-out run to recordings/demo.rrd and monitor the "
                                   "held-out runs for faults (recordings/demo-model/monitor).",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("recordings/demo"), help="recordings folder (replaced)")
    p.add_argument("--model-out", type=Path, default=Path("recordings/demo-model"),
                   help="training run folder (replaced)")
    p.add_argument("--runs", type=positive_int, default=48, help="runs to simulate")
    p.add_argument("--steps", type=positive_int, default=600, help="samples per run (0.1 min each)")
    p.add_argument("--rrd", type=Path, default=Path("recordings/demo.rrd"), help="Rerun recording (replaced)")
    p.add_argument("--train-steps", type=positive_int, default=2000, help="optimiser steps of the small model")
    p.add_argument("--calibration-hours", type=positive_float, default=50.0,
                   help="hours of fault-free operation simulated to calibrate the monitor on (a small budget: a "
                        "threshold for one false alarm a day rests well on 200 h)")
    p.add_argument("--workers", type=positive_int, default=2, help="worker processes")
    p.add_argument("--seed", type=nonneg_int, default=0, help="campaign and training seed")
    p.add_argument("--design", choices=("anchored", "dreamer"), default="anchored",
                   help="the world model trained: anchored (the forecast starts from the last measurement) or "
                        "dreamer (DreamerV3's)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def cmd_demo(args) -> int:
    from worldmodel.config import demo_config
    from worldmodel.data.loader import load
    from worldmodel.errors import DataError
    from worldmodel.training.trainer import train

    from worldmodel import outputs

    outputs.folder(args.out)  # before minutes of work: every output can be written where it is asked for
    outputs.folder(args.model_out, "--model-out")
    outputs.file(args.rrd, "--rrd")
    started = time.perf_counter()
    quiet = ["--quiet"] if args.quiet else []
    print(f"[1/6] simulating {args.runs} reactor runs (mixed coolant policies, random faults) into {args.out}")
    _run(["simulate", "cstr", "--runs", str(args.runs), "--steps", str(args.steps), "--seed", str(args.seed),
          "--out", str(args.out), "--fault", "random", "--workers", str(args.workers), "--overwrite", *quiet])
    print("[2/6] what was recorded:")
    _run(["info", str(args.out)], check=False)  # a warning about a recording is printed, not fatal here
    cfg = demo_config(args.train_steps, args.seed, args.design)
    print(f"[3/6] training a small {cfg.model.design} RSSM ({cfg.model.deter} deter, {cfg.model.stoch}x"
          f"{cfg.model.classes} categorical) for {args.train_steps} steps into {args.model_out}")
    data = load([args.out], cfg.data, cfg.train.seq)
    if args.model_out.exists():
        shutil.rmtree(args.model_out)
    result = train(data, args.model_out, cfg, progress=not args.quiet)
    nmse = ", ".join(f"h{k[6:]} {v:.3f}" for k, v in result.items() if k.startswith("nmse_h"))
    print(f"validation on {len(data.val)} held-out runs: open-loop normalised MSE, mean of the readings, {nmse} "
          f"(1.0 = no better than the training mean)")
    ckpt, report = args.model_out / "checkpoint.pt", args.model_out / "evaluation"
    print(f"[4/6] evaluating against persistence and ARX on the held-out runs into {report}")
    horizon = min(50, args.steps - cfg.train.context)
    _run(["evaluate", str(ckpt), str(args.out), "--out", str(report), "--horizon", str(horizon), "--samples", "8",
          "--seed", str(args.seed), "--overwrite", *quiet])
    print(f"[5/6] writing the rollout of a held-out run (real vs imagined, KL surprise) to {args.rrd}")
    _run(["rollout", str(ckpt), str(args.out), "--out", str(args.rrd), "--seed", str(args.seed), "--overwrite",
          *quiet])
    monitored = args.model_out / "monitor"
    print(f"[6/6] monitoring the {len(data.val)} held-out runs for faults (alarms into {monitored}/alarms.json and "
          f"{args.rrd}), calibrated to 1 false alarm a day on {args.calibration_hours:g} h of fresh fault-free runs "
          f"simulated from the campaign's metadata" + (" (a small budget for the demo: the threshold's rate is "
                                                       "known only roughly; 'worldmodel monitor' simulates 200 h)"
                                                       if args.calibration_hours < 192 else ""))
    try:
        _run(["monitor", str(ckpt), *(ep.name for ep in data.val), "--out", str(monitored), "--training-data",
              str(args.out), "--calibration-hours", f"{args.calibration_hours:g}", "--allow-short-calibration",
              "--rrd", str(args.rrd), "--seed", str(args.seed), *quiet])
    except DataError as exc:  # e.g. every held-out run has a fault: nothing to calibrate the alarms on
        print(f"skipped monitoring: {exc}")
    print(f"demo done in {time.perf_counter() - started:.0f} s. Next: 'rerun {args.rrd}' opens the rollout; "
          f"{report}/nmse_vs_horizon.png and traces.png show the evaluation, {monitored}/alarms.json the "
          f"alarms; 'worldmodel info "
          f"{args.out}/run-00000.mcap' describes a recording; the model is {ckpt}, its metrics "
          f"{args.model_out}/metrics.jsonl, its curves 'tensorboard --logdir {args.model_out}'")
    return 0


def _run(argv: list[str], check: bool = True) -> None:
    """One worldmodel subcommand, in this process, with its flags parsed as on the command line."""
    from . import COMMANDS, build_parser

    args = build_parser().parse_args(argv)
    code = COMMANDS[args.command](args)
    if code and check:
        raise RuntimeError(f"'worldmodel {' '.join(argv)}' failed with exit code {code}")
