"""``worldmodel evaluate``: open-loop prediction of world models against baselines on held-out runs.

The flags map onto :class:`worldmodel.evaluation.evaluate.EvalConfig`; the report's schema is in :mod:`worldmodel.evaluation.evaluate`.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from worldmodel import outputs
from worldmodel.device import require_device

from .args import DEVICE_HELP, UsageError, device, nonneg_float, nonneg_int, positive_float, positive_int


def _lags(text: str) -> tuple[int | None, int | None]:
    """'auto', 'P' (q = p) or 'P,Q' -> (p, q)."""
    if text == "auto":
        return None, None
    try:
        parts = [int(v) for v in text.split(",")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        parts *= 2
    if len(parts) != 2 or parts[0] < 1 or parts[1] < 0:
        raise argparse.ArgumentTypeError(f"expected auto, P or P,Q with P >= 1 and Q >= 0, got {text!r}")
    return parts[0], parts[1]


def _named_checkpoint(text: str) -> tuple[str | None, Path]:
    """'NAME=PATH' or 'PATH' (a checkpoint file or its run folder) -> (NAME or None, checkpoint file)."""
    from worldmodel import checkpoint

    name, sep, rest = text.partition("=")
    if sep and name and "/" not in name and os.sep not in name:
        text = rest
    else:
        name = None
    return name, checkpoint.resolve(text)


def add_evaluate(sub) -> None:
    p = sub.add_parser(
        "evaluate", help="score open-loop prediction of world models against baselines on held-out runs",
        description="On the checkpoint's held-out runs, observe --context steps, imagine --horizon steps under "
                    "the recorded actions and compare with what was recorded: normalised MSE per horizon and "
                    "channel (mean and spread across runs), the first horizon where it exceeds --threshold, and "
                    "the calibration of --samples samples (50 % / 90 % interval coverage, CRPS). Persistence "
                    "and ARX baselines (fitted on the training runs) and the --compare checkpoints are scored on "
                    "the same windows. Writes OUT/metrics.json, OUT/nmse_vs_horizon.png and OUT/traces.png and "
                    "prints a table.")
    p.add_argument("checkpoint", metavar="CKPT",
                   help="checkpoint file or run folder, optionally NAME=CKPT; its split defines the held-out runs")
    p.add_argument("data", nargs="+", type=Path, metavar="DATA",
                   help="the recordings it was trained on (.mcap files or folders)")
    p.add_argument("--out", type=Path, required=True, help="report folder")
    p.add_argument("--context", type=positive_int, default=None,
                   help="observed steps before imagining (default: the checkpoint's training context)")
    p.add_argument("--horizon", type=positive_int, default=50, help="imagined steps, all scored (default 50)")
    p.add_argument("--samples", type=positive_int, default=16,
                   help="samples of the predictive distribution; 1: point predictions only (default 16)")
    p.add_argument("--windows-per-run", type=positive_int, default=4,
                   help="evenly spaced windows per held-out run (default 4)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of the sampling (default 0)")
    p.add_argument("--compare", nargs="+", action="extend", default=[], metavar="[NAME=]CKPT",
                   help="further checkpoints trained on the same data and split, scored in the same report "
                        "(give it after DATA)")
    p.add_argument("--arx-lags", type=_lags, default=(2, 2), metavar="P[,Q]|auto",
                   help="ARX output and input lags, or auto: p = q chosen on the training runs (default 2,2)")
    p.add_argument("--ridge", type=nonneg_float, default=1e-4,
                   help="ARX ridge penalty per training row on standardised regressors (default 1e-4)")
    p.add_argument("--min-runs", type=positive_int, default=2,
                   help="fewest held-out runs long enough for context + horizon (default 2)")
    p.add_argument("--threshold", type=positive_float, default=0.1,
                   help="normalised MSE that ends the useful horizon (default 0.1, the Lab criterion)")
    p.add_argument("--no-observation-noise", action="store_true",
                   help="score world models' latent samples alone: without each reading's one-step error as noise "
                        "(their intervals then leave out the instruments' noise)")
    p.add_argument("--plot-runs", type=nonneg_int, default=3, help="runs in the trace figure, 0: none (default 3)")
    p.add_argument("--device", type=device, default="cpu", help=DEVICE_HELP)
    p.add_argument("--overwrite", action="store_true", help="replace an earlier report in OUT")
    p.add_argument("--no-cache", action="store_true", help="do not use or write the decoded-recording cache")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def cmd_evaluate(args) -> int:
    from plants.lock import hold

    with hold(args.out):
        return _evaluate(args)


def _evaluate(args) -> int:
    from worldmodel.evaluation import plots
    from worldmodel.evaluation.evaluate import EvalConfig, evaluate, write_report

    require_device(args.device, lambda message: UsageError(f"worldmodel evaluate: error: {message}"))
    metrics_path = outputs.folder(args.out) / "metrics.json"  # the outputs are checked before any work
    if metrics_path.exists() and not args.overwrite:
        raise FileExistsError(f"{metrics_path} exists: pass --overwrite to replace it, or choose another --out")
    for name in ("nmse_vs_horizon.png", "traces.png"):
        outputs.file(args.out / name)
    cfg = EvalConfig(context=args.context, horizon=args.horizon, samples=args.samples,
                     windows_per_run=args.windows_per_run, seed=args.seed, arx_p=args.arx_lags[0],
                     arx_q=args.arx_lags[1], ridge=args.ridge, min_runs=args.min_runs, lab_threshold=args.threshold,
                     device=args.device, observation_noise=not args.no_observation_noise)
    checkpoints = [_named_checkpoint(args.checkpoint)] + [_named_checkpoint(c) for c in args.compare]
    report, arrays = evaluate(checkpoints, args.data, cfg, progress=not args.quiet, cache=not args.no_cache)
    args.out.mkdir(parents=True, exist_ok=True)
    written = [args.out / "nmse_vs_horizon.png"]
    with outputs.writing(written[0]):
        plots.nmse_vs_horizon(report, written[0])
    if args.plot_runs:
        written.append(args.out / "traces.png")
        with outputs.writing(written[-1]):
            plots.traces(report, arrays, written[-1], runs=args.plot_runs)
    with outputs.writing(metrics_path):
        write_report(metrics_path, report)  # last: a metrics.json means the report is complete
    print(table(report))
    print(f"wrote {', '.join(str(p) for p in [metrics_path, *written])}")
    return 0


def _fmt(value, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}g}"


def table(report: dict) -> str:
    """A compact text table: per model, nmse at a few horizons, Lab horizon, calibration."""
    cfg, data = report["config"], report["data"]
    H = cfg["horizon"]
    shown = sorted({h for h in (1, 5, 10, 20, 50) if h <= H} | {H})
    head = (f"{'model':<18}" + "".join(f"{'nmse@' + str(h):>10}" for h in shown) + f"{'lab h':>7}"
            + f"{'mean@' + str(H):>10}{'cov50':>7}{'cov90':>7}{'crps':>8}")
    lines = [f"open-loop prediction on {data['runs_evaluated']} held-out runs ({len(data['windows'])} windows), "
             f"context {cfg['context']}, horizon {H}, {cfg['samples']} samples (seed {cfg['seed']}); normalised "
             f"MSE of the point prediction, 1 = training mean; lab h = first horizon above {cfg['lab_threshold']:g}",
             head]
    for name, m in report["models"].items():
        lab = m["lab_horizon"]
        row = f"{name:<18}" + "".join(f"{_fmt(m['nmse']['mean'][h - 1]):>10}" for h in shown)
        row += f"{(str(lab) if lab is not None else '>' + str(H)):>7}"
        s = m["samples"]
        if s is None:
            row += f"{'-':>10}{'-':>7}{'-':>7}{'-':>8}"
        else:
            row += (f"{_fmt(s['nmse_of_mean']['mean'][H - 1]):>10}{_fmt(s['overall']['coverage_50'], 2):>7}"
                    f"{_fmt(s['overall']['coverage_90'], 2):>7}{_fmt(s['overall']['crps']):>8}")
        lines.append(row)
    lines.append("")
    lines.extend(readings_table(report, shown))
    arx = next((n for n, m in report["models"].items() if m["kind"] == "arx"), None)
    for name, m in report["models"].items():
        if m["kind"] == "world_model" and arx is not None:
            lines.append(verdict(report, name, arx))
            lines.append(verdict_best(report, name, arx))
            if m.get("filtering"):
                f = m["filtering"]
                parts = [f"{short} x{f['reconstruction'][full] / f['arx_one_step'][full]:.2f}"
                         for full, short in _reading_names(report).items() if f["arx_one_step"][full]]
                lines.append(f"{name} holds the present: its reconstruction (o_t in hand) over ARX's one-step "
                             f"forecast, per reading: " + ", ".join(parts))
    if not data["training_split_matches_checkpoint"]:
        lines.append("note: the data's training split differs from the checkpoint's (see the warning above)")
    return "\n".join(lines)


def _reading_names(report: dict) -> dict[str, str]:
    from worldmodel.data.readings import short_name

    names = list(report["data"]["readings"])
    return {n: short_name(n, names) for n in names}


def readings_table(report: dict, shown: list[int]) -> list[str]:
    """Per reading, a row per model: the normalised MSE at the horizons ``shown``."""
    names, models = _reading_names(report), report["models"]
    first = max(16, *(len(n) + 2 for n in names.values()))
    second = max(14, *(len(n) + 2 for n in models))
    lines = ["per reading (a spectrum: its leading principal components), normalised MSE of the point prediction:",
             f"{'reading':<{first}}{'model':<{second}}" + "".join(f"{'h' + str(h):>9}" for h in shown)]
    rows = [(short, {n: m["readings"][full]["nmse"]["mean"] for n, m in models.items()})
            for full, short in names.items()]
    rows.append(("mean of readings", {n: m["nmse"]["mean"] for n, m in models.items()}))
    for short, curves in rows:
        for i, (name, curve) in enumerate(curves.items()):
            lines.append(f"{short if i == 0 else '':<{first}}{name:<{second}}"
                         + "".join(f"{_fmt(curve[h - 1]):>9}" for h in shown))
    return lines


SHORT_HORIZONS, SHORT_SLACK, NOISE_SLACK, NOISE_LEVEL = 4, 1.1, 1.05, 0.5
"""The accuracy target's allowance (README, Targets): within 10 % of the better baseline at horizons 1-4, no
worse from 5; a reading the better baseline cannot predict one step ahead (normalised MSE >= 0.5: noise around a
setpoint) within 5 % everywhere."""


def verdict_best(report: dict, model: str, arx: str) -> str:
    """One line: reading by reading, the horizons at which ``model`` misses the accuracy target against the
    better of persistence and ARX."""
    H = report["config"]["horizon"]
    parts = []
    for full, short in _reading_names(report).items():
        ours = report["models"][model]["readings"][full]["nmse"]["mean"]
        best = [min(a, b) if a is not None and b is not None else a if b is None else b
                for a, b in zip(report["models"]["persistence"]["readings"][full]["nmse"]["mean"],
                                report["models"][arx]["readings"][full]["nmse"]["mean"])]
        noise = best[0] is not None and best[0] >= NOISE_LEVEL
        missed = [h for h in range(1, H + 1) if best[h - 1] is not None and not (
            ours[h - 1] is not None and ours[h - 1] <= best[h - 1] * (
                NOISE_SLACK if noise else SHORT_SLACK if h <= SHORT_HORIZONS else 1.0))]
        parts.append(f"{short} yes" if not missed else f"{short} misses {len(missed)} (first h{missed[0]})")
    return (f"{model} within the target of the better of persistence and {arx} (x1.1 at h1-{SHORT_HORIZONS}, "
            f"x1.0 after): " + ", ".join(parts))


def verdict(report: dict, model: str, baseline: str) -> str:
    """One line: reading by reading, at which horizons ``model`` predicts better than ``baseline``."""
    H = report["config"]["horizon"]
    parts = []
    for full, short in _reading_names(report).items():
        ours = report["models"][model]["readings"][full]["nmse"]["mean"]
        theirs = report["models"][baseline]["readings"][full]["nmse"]["mean"]
        better = [a is not None and b is not None and a <= b for a, b in zip(ours, theirs)]
        if all(better):
            parts.append(f"{short} yes")
        elif not any(better):
            parts.append(f"{short} no")
        elif better[-1] and all(better[better.index(True):]):
            parts.append(f"{short} from h{better.index(True) + 1}")
        else:
            parts.append(f"{short} at {sum(better)}/{H} horizons")
    return f"{model} beats {baseline} at every horizon 1..{H}: " + ", ".join(parts)
