"""What an exploration leaves: OUT/report.json (the decisions, the real runs against always-real, the accepted
error, seeds and versions), OUT/tradeoff.json and OUT/tradeoff.png (real runs saved against the error accepted,
over thresholds), OUT/outcomes.npz (imagined, true and used outcomes per candidate), beside the MCAP recordings of
every real run: OUT/start (the simulated context, without a reference), OUT/calibration, OUT/real (the runs the
loop asked for), OUT/scoring (the accepted candidates, simulated afterwards only to score them).
"""

from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path

import numpy as np

from plants.files import write_atomic, write_json
from plants.provenance import versions
from plants.recording import Columns

from .loop import WorkbenchConfig
from .plant import Start, candidate_initial_state

FOLDERS = ("start", "calibration", "real", "scoring")
FILES = ("report.json", "tradeoff.json", "tradeoff.png", "outcomes.npz")


def prepare_output(out: Path, overwrite: bool) -> None:
    """Make ``out`` ready for an exploration: an earlier one's files and folders there are removed with
    ``overwrite``, else an error; whatever else is in ``out`` is left alone."""
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out} exists and is not a folder")
    ours = [out / n for n in FOLDERS + FILES if (out / n).exists()]
    if ours and not overwrite:
        raise FileExistsError(f"{ours[0]} exists (an earlier exploration); choose another --out or pass --overwrite")
    for path in ours:
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    out.mkdir(parents=True, exist_ok=True)


def explore_report(report: dict, cfg: WorkbenchConfig, checkpoints, state: dict, start: Start,
                   calibration_data=None) -> dict:
    """report.json: the loop's figures (:func:`worldmodel.workbench.explore`) with the configuration, the
    checkpoints (paths; the first one's step, configuration and versions), the start and the versions here."""
    return {"kind": "worldmodel-explore", "version": 1, **report,
            "uncertainty_definition": "mean over steps and observation dimensions of the variance across the "
                                      "imagined samples of obs / obs_std (training split); units of the nmse",
            "config": {**dataclasses.asdict(cfg), "threshold": _json_threshold(cfg.threshold),
                       "calibration_data": [str(p) for p in calibration_data or []]},
            "checkpoints": [str(p) for p in checkpoints], "checkpoint_step": state.get("step"),
            "checkpoint_config": state.get("config"), "checkpoint_versions": state.get("versions"),
            "start": {"source": start.source, "context_steps": cfg.context, "state": start.x,
                      "candidate_initial_state": candidate_initial_state(start)},
            "versions": versions("worldmodel", "plants", "torch", "numpy", "scipy", "python")}


def _json_threshold(t: float | None):
    return "auto" if t is None else (t if math.isfinite(t) else "inf")


def write_outputs(out: Path, report: dict, arrays: dict, columns) -> dict[str, Path]:
    """report.json, tradeoff.json, outcomes.npz, tradeoff.png in ``out``, each written atomically. columns: the
    model's (:class:`plants.recording.Columns` or the stored form), in the npz as "topic:field:size" per field."""
    files = {name: out / name for name in FILES}
    write_json(files["report.json"], report, allow_nan=False)
    curve = {"tolerance": report["config"]["tolerance"], "threshold": report["threshold"],
             "note": "real_runs and saved_runs of the N candidates at each threshold (calibration runs not included)",
             "points": report["tradeoff"]}
    write_json(files["tradeoff.json"], curve, allow_nan=False)

    def npz(p: Path) -> None:
        with open(p, "wb") as f:
            np.savez(f, **arrays, columns=np.array([f"{c.topic}:{c.field}:{c.size}" for c in Columns.of(columns)]))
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
