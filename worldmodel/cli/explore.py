"""``worldmodel explore``: the workbench loop (:mod:`worldmodel.workbench`) on a reactor, and its report files.

OUT/report.json (the decisions, the real runs against always-real, the accepted error, seeds and versions),
OUT/tradeoff.json and OUT/tradeoff.png (real runs saved against the error accepted, over thresholds),
OUT/outcomes.npz (imagined, true and used outcomes per candidate), and the MCAP recordings of every real run:
OUT/start (the simulated context, without --reference), OUT/calibration, OUT/real (the runs the loop asked for),
OUT/scoring (the accepted candidates, simulated afterwards only to score them).
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
from pathlib import Path

from plants.files import write_atomic, write_json
from plants.provenance import versions
from .args import DEVICE_HELP, UsageError, device, fraction, nonneg_int, positive_float, positive_int, usage_error

_FOLDERS = ("start", "calibration", "real", "scoring")
_FILES = ("report.json", "tradeoff.json", "tradeoff.png", "outcomes.npz")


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


def _prepare(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out} exists and is not a folder")
    ours = [out / n for n in _FOLDERS + _FILES if (out / n).exists()]
    if ours and not overwrite:
        raise FileExistsError(f"{ours[0]} exists (an earlier exploration); choose another --out or pass --overwrite")
    for path in ours:
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    out.mkdir(parents=True, exist_ok=True)


def load_ensemble(paths, device: str):
    """(models, first checkpoint's state) for one or more checkpoints trained on the same channels."""
    from worldmodel.errors import CheckpointError
    from worldmodel.training.trainer import load_model

    models, states = zip(*(load_model(p, device) for p in paths))
    for p, s in zip(paths[1:], states[1:]):
        if s["data"] != states[0]["data"]:
            raise CheckpointError(f"{p}: trained on other channels than {paths[0]}; an ensemble needs the same data")
    return list(models), states[0]


def write_outputs(out: Path, report: dict, arrays: dict, columns) -> dict[str, Path]:
    """report.json, tradeoff.json, outcomes.npz, tradeoff.png in ``out``, each written atomically."""
    import numpy as np

    files = {name: out / name for name in _FILES}
    write_json(files["report.json"], report, allow_nan=False)
    curve = {"tolerance": report["config"]["tolerance"], "threshold": report["threshold"],
             "note": "real_runs and saved_runs of the N candidates at each threshold (calibration runs not included)",
             "points": report["tradeoff"]}
    write_json(files["tradeoff.json"], curve, allow_nan=False)

    def npz(p: Path) -> None:
        with open(p, "wb") as f:
            np.savez(f, **arrays, columns=np.array([f"{t}:{n}:{s}" for t, n, s in columns]))
    write_atomic(files["outcomes.npz"], npz)
    write_atomic(files["tradeoff.png"], lambda p: plot(report, p))
    return files


def plot(report: dict, path: Path) -> None:
    """Two panels: accepted error against real runs saved, and uncertainty against error per candidate."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts, tol = report["tradeoff"], report["config"]["tolerance"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    saved = [q["saved_runs"] for q in pts if q["accepted_nmse_mean"] is not None]
    a.step(saved, [q["accepted_nmse_mean"] for q in pts if q["accepted_nmse_mean"] is not None], where="post",
           label="mean of accepted")
    a.step(saved, [q["accepted_nmse_max"] for q in pts if q["accepted_nmse_max"] is not None], where="post",
           ls="--", label="worst accepted")
    a.axhline(tol, color="grey", lw=0.8, ls=":", label=f"tolerance {tol:g}")
    if report["accepted"]:
        a.plot([report["accepted"]], [report["accepted_nmse_mean"]], "o", color="red",
               label=f"threshold {_fmt(report['threshold'])} ({report['threshold_source']})")
    a.set(xlabel=f"real runs saved of {report['always_real_runs']} (calibration not counted)",
          ylabel="normalised MSE of accepted predictions", yscale="log", title="threshold trade-off")
    a.legend(fontsize=8)
    cands = report["candidates"]
    for real, colour, label in ((True, "tab:orange", "run for real"), (False, "tab:blue", "accepted")):
        sel = [c for c in cands if c["real"] == real]
        b.scatter([c["uncertainty"] for c in sel], [c["nmse"] for c in sel], s=18, color=colour, label=label)
    if report["calibration"]:
        b.scatter(report["calibration"]["uncertainty"], report["calibration"]["nmse"], s=22, marker="x",
                  color="k", label="calibration")
    if isinstance(report["threshold"], float) and report["threshold"] > 0:
        b.axvline(report["threshold"], color="red", lw=0.8, label="threshold")
    b.axhline(tol, color="grey", lw=0.8, ls=":")
    b.set(xlabel="uncertainty (normalised predictive variance)", ylabel="normalised MSE against the real run",
          xscale="log", yscale="log", title=f"rank correlation: candidates {_fmt(report['spearman_uncertainty_nmse'])}"
          f", calibration {_fmt(report['calibration_spearman_uncertainty_nmse'])}")
    b.legend(fontsize=8)
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)


def _fmt(x) -> str:
    return f"{x:.3g}" if isinstance(x, float) else str(x)


def cmd_explore(args) -> int:
    import dataclasses

    from tqdm import tqdm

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
    models, state = load_ensemble(args.checkpoint, args.device)
    data = state["data"]
    columns = [tuple(c) for c in data["columns"]]
    if data["spec"]["action_size"] != 1:
        raise W.DataError(f"{args.checkpoint[0]}: explore plans one coolant input; this model takes "
                          f"{data['spec']['action_size']} actions")
    if args.reference is not None:  # checked before anything in OUT is touched
        start = W.start_from_recording(args.reference, columns, data["action_topics"], cfg.context)
        _prepare(args.out, args.overwrite)
    else:
        _prepare(args.out, args.overwrite)
        start = W.simulated_start(columns, data["action_topics"], cfg.context, cfg.seed, args.out / "start")
    bar = tqdm(desc="explore", unit="step", disable=args.quiet, file=sys.stderr, dynamic_ncols=True, delay=1.0)
    try:
        report, arrays = W.explore(models, columns, data["action_topics"], start, cfg, args.out, bar,
                                   calibration_data=args.calibration_data)
    finally:
        bar.close()
    report = {"kind": "worldmodel-explore", "version": 1, **report,
              "uncertainty_definition": "mean over steps and observation dimensions of the variance across the "
                                        "imagined samples of obs / obs_std (training split); units of the nmse",
              "config": {**dataclasses.asdict(cfg), "threshold": _json_threshold(cfg.threshold),
                         "calibration_data": [str(p) for p in args.calibration_data or []]},
              "checkpoints": [str(p) for p in args.checkpoint], "checkpoint_step": state.get("step"),
              "checkpoint_config": state.get("config"), "checkpoint_versions": state.get("versions"),
              "start": {"source": start.source, "context_steps": cfg.context, "state": start.x,
                        "candidate_initial_state": W.candidate_initial_state(start)},
              "versions": versions("worldmodel", "plants", "torch", "numpy", "scipy", "python")}
    files = write_outputs(args.out, report, arrays, columns)
    print(format_report(report))
    print(f"wrote {files['report.json']}, {files['tradeoff.json']}, {files['tradeoff.png']}, "
          f"{files['outcomes.npz']} and the real runs' recordings under {args.out}")
    return 0


def _json_threshold(t: float | None):
    return "auto" if t is None else (t if math.isfinite(t) else "inf")


def format_report(r: dict) -> str:
    """The report's figures in a few lines."""
    def f(x):
        return "-" if x is None else f"{x:.4f}"
    cal = f" + {r['calibration_runs']} calibration" if r["calibration_runs"] else ""
    how = r["threshold_source"]
    if r["calibration"]:
        c = r["calibration"]
        how = (f"calibrated on {c['runs']} simulated runs" if c["source"] == "simulated"
               else f"calibrated on {len(c['windows'])} windows of recordings")
    return "\n".join([
        f"threshold {_fmt(r['threshold'])} ({how}) on the normalised predictive variance",
        f"real runs: {r['real_runs']}{cal} = {r['real_runs_total']} against {r['always_real_runs']} always-real: "
        f"{r['saved_runs']} saved ({100 * r['saved_fraction']:.0f} %)",
        f"accepted without a run: {r['accepted']}; their normalised MSE against the truth: mean "
        f"{f(r['accepted_nmse_mean'])}, worst {f(r['accepted_nmse_max'])}, {r['accepted_over_tolerance']} above "
        f"the tolerance {r['config']['tolerance']:g}",
        f"for comparison, every candidate accepted: mean {f(r['all_nmse_mean'])}; the ones run for real would "
        f"have had {f(r['real_nmse_mean'])}",
        f"Spearman(uncertainty, error): candidates {_fmt(r['spearman_uncertainty_nmse'])}, calibration "
        f"{_fmt(r['calibration_spearman_uncertainty_nmse'])}",
    ])
