"""``worldmodel explore``: the workbench loop (:mod:`worldmodel.workbench`) on a reactor; the files it writes
are described in :mod:`worldmodel.workbench.report`."""

from __future__ import annotations

import argparse
from pathlib import Path

from worldmodel import progress

from .args import DEVICE_HELP, UsageError, device, fraction, nonneg_int, positive_float, positive_int, usage_error


def _threshold(text: str) -> float | None:
    if text == "auto":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a number >= 0 (inf allowed), got {text!r}") from None
    if not value >= 0:  # NaN too
        raise argparse.ArgumentTypeError(f"expected 'auto' or a number >= 0 (inf allowed), got {text}")
    return value


FAMILIES = ("prbs", "sine", "constant", "open-loop")
"""Candidate families, as in worldmodel.workbench (not imported here: the parser must not load torch)."""


def add_explore(sub) -> None:
    p = sub.add_parser(
        "explore", help="candidate reactor experiments: ask the world model, run the plant only when unsure",
        description="The workbench loop. For each candidate coolant schedule (drawn with --seed from an open-loop "
                    "policy family), the world model observes the plant's present (--context real readings) and "
                    "imagines the experiment --samples times; the candidate is simulated for real only if the "
                    "spread of those samples (normalised variance, the units of the normalised MSE) is above "
                    "--threshold. Accepted candidates are simulated afterwards for scoring only. Reports real "
                    "runs against always-real and the accepted prediction error, with the threshold's trade-off.")
    p.add_argument("checkpoint", nargs="+", type=Path, metavar="CKPT",
                   help="checkpoint.pt of a model trained on reactor recordings; several: an ensemble")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--candidates", type=positive_int, default=16, help="candidate experiments (default 16)")
    p.add_argument("--threshold", type=_threshold, default=None, metavar="X|auto",
                   help="uncertainty above which a candidate runs for real; 0 runs all, inf none; auto (default) "
                        "calibrates it on --calibration extra real runs")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of candidates, runs and samples (default 0)")
    p.add_argument("--samples", type=positive_int, default=16, help="imagined samples per candidate, >= 2 (16)")
    p.add_argument("--horizon", type=positive_int, default=50, help="experiment length, samples (default 50)")
    p.add_argument("--context", type=positive_int, default=16, help="real readings observed first (default 16)")
    p.add_argument("--policy", choices=FAMILIES, default="prbs",
                   help="candidate family: prbs coolant steps (default), sine sweeps, constant steps, or open-loop "
                        "(the three in turn)")
    p.add_argument("--reference", type=Path, default=None, metavar="MCAP",
                   help="a reactor recording whose first --context samples are the plant's present, and whose "
                        "configuration the candidates use (default: simulate a short start run into OUT/start)")
    p.add_argument("--calibration", type=positive_int, default=8,
                   help="calibration cases for --threshold auto: simulated runs of the candidate family (counted "
                        "as real runs), or windows of --calibration-data (default 8)")
    p.add_argument("--calibration-data", nargs="+", type=Path, default=None, metavar="MCAP",
                   help="auto: calibrate on windows of these held-out reactor recordings (files or folders; "
                        "--calibration windows in all, not counted as real runs) instead of simulated runs")
    p.add_argument("--tolerance", type=positive_float, default=0.1,
                   help="acceptable normalised MSE of an accepted prediction (default 0.1)")
    p.add_argument("--risk", type=fraction, default=0.1,
                   help="auto: largest share of accepted calibration runs above --tolerance (default 0.1)")
    p.add_argument("--device", type=device, default="cpu", help=DEVICE_HELP)
    p.add_argument("--overwrite", action="store_true", help="replace an earlier exploration in OUT")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _usage(message: str) -> UsageError:
    return usage_error("explore", message)


def cmd_explore(args) -> int:
    from plants.recording import Columns
    from worldmodel import workbench as W

    if args.calibration_data and args.threshold is not None:
        raise _usage("--calibration-data calibrates --threshold auto; it cannot go with a given threshold")
    if args.samples < 2:
        raise _usage("--samples must be >= 2: the uncertainty is the spread of the samples")
    try:
        cfg = W.WorkbenchConfig(candidates=args.candidates, threshold=args.threshold, samples=args.samples,
                                horizon=args.horizon, context=args.context, policy=args.policy, seed=args.seed,
                                calibration=args.calibration, tolerance=args.tolerance, risk=args.risk)
    except ValueError as exc:
        raise _usage(str(exc)) from None
    models, state = W.load_ensemble(args.checkpoint, args.device)
    data = state["data"]
    columns = Columns.of(data["columns"])
    if args.reference is not None:  # checked before anything in OUT is touched
        start = W.start_from_recording(args.reference, columns, data["action_topics"], cfg.context)
        W.prepare_output(args.out, args.overwrite)
    else:
        W.prepare_output(args.out, args.overwrite)
        start = W.simulated_start(columns, data["action_topics"], cfg.context, cfg.seed, args.out / "start")
    bar = progress.bar(desc="explore", unit="step", quiet=args.quiet)
    try:
        report, arrays = W.explore(models, columns, data["action_topics"], start, cfg, args.out, bar,
                                   calibration_data=args.calibration_data)
    finally:
        bar.close()
    report = W.explore_report(report, cfg, args.checkpoint, state, start, args.calibration_data)
    files = W.write_outputs(args.out, report, arrays, columns)
    print(W.format_report(report))
    print(f"wrote {files['report.json']}, {files['tradeoff.json']}, {files['tradeoff.png']}, "
          f"{files['outcomes.npz']} and the real runs' recordings under {args.out}")
    return 0
