#!/usr/bin/env python
"""Accuracy of the world model per physical reading, over training seeds, against persistence, ARX and (the
reactor) its physics floor: the targets of the README's accuracy table, measured in one place.

    python benchmarks/bench_accuracy.py [--suites reactor,reactor-b,cartpole,walker] [--seeds 3]
                                        [--budget demo|default] [--train-steps N] [--out DIR] [--results [FILE]]

Suites (each simulated once into OUT/SUITE/data, then trained per seed and split):

- ``reactor``: the demo's campaign (48 runs x 600 steps, mixed coolant policies, random faults, seed 0);
- ``reactor-b``: one it is not tuned on: other seeds and another policy mix (16 runs each of PRBS steps, PI
  control and sine sweeps, random faults, seeds 101-103);
- ``cartpole``, ``walker``: dm_control cartpole-swingup and walker-walk (40 episodes x 500 steps, OU actions),
  each on two held-out splits (split seeds 0 and 1).

Every model is scored by ``worldmodel evaluate`` (16 samples, horizon 50; context 16 for the reactor, 5 for
dm_control). The targets, on the mean over seeds (each seed is reported too):

- beats: for every reading, the model's normalised MSE <= 1.1 x the better of persistence's and ARX's at
  horizons 1-4 and <= 1.0 x at every horizon 5-50; a reading the best baseline cannot predict (its normalised MSE
  >= 0.5 at horizon 1: noise around a setpoint, like the coolant flow) passes within 5 % at every horizon;
- reconstruction: every reading's posterior reconstruction (o_t in hand, every step of the windows observed) no
  worse than ARX's one-step forecast over the same steps (``evaluate``'s ``filtering`` scores);
- plausibility: the imagined median's mean absolute step-to-step change, per reading, <= 1.5 x that of the
  noise-free truth over the same windows (the reactor's ``/cstr/state`` fields of the same name; dm_control's
  observations, which carry no noise);
- calibration: the 90 % interval covers 85-95 % of each reading at horizons 1, 10 and 50.

The reactor's physics floor (the gap to the forecast with known disturbances, examples/prediction_floor.py), the
comparison with the baselines on the windows without a fault or runaway up to h50, and for the reactor suites the
beats and calibration targets on a fresh campaign of the suite's recipe under other seeds (48 runs, every one held
out: OUT/SUITE/fresh) are printed beside them, not counted.

Runs that finished are kept, and their figures (``scores.json`` beside each checkpoint): a second call only
scores what changed (``--again`` retrains). ``--budget demo`` trains the demo's small model (``worldmodel demo``'s
configuration); ``default`` the defaults of ``worldmodel train``. Writes
OUT/accuracy-VARIANT.json and, with ``--results``, the tables into docs/results.md (section accuracy; an ablation
with ``--set`` into a section of its own).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))  # prediction_floor's physics forecasts

HORIZON, SAMPLES, NOISE_LEVEL, SLACK, SHORT, SHORT_SLACK = 50, 16, 0.5, 1.05, 4, 1.1
SUITES = {
    "reactor": {"plant": "cstr", "campaigns": [("mixed", 48, 0)], "steps": 600, "context": 16, "splits": (0,),
                "first": 1, "fresh": [("mixed", 48, 7)]},
    "reactor-b": {"plant": "cstr", "campaigns": [("prbs", 16, 101), ("pi", 16, 102), ("sine", 16, 103)],
                  "steps": 600, "context": 16, "splits": (0,), "first": 1,
                  "fresh": [("prbs", 16, 201), ("pi", 16, 202), ("sine", 16, 203)]},
    "cartpole": {"plant": "dmc:cartpole-swingup", "campaigns": [("ou", 40, 0)], "steps": 500, "context": 5,
                 "splits": (0, 1), "first": 1},
    "walker": {"plant": "dmc:walker-walk", "campaigns": [("ou", 40, 0)], "steps": 500, "context": 5,
               "splits": (0, 1), "first": 1},
}


def simulate(suite: dict, out: Path, quiet: bool, key: str = "campaigns") -> list[Path]:
    """The suite's campaigns (``key`` 'fresh': its fresh ones) simulated into OUT, each once; their folders."""
    from worldmodel.cli import main

    folders = []
    for policy, runs, seed in suite[key]:
        folder = out / f"{policy}-{seed}"
        if len(list(folder.glob("*.mcap"))) != runs:
            extra = ["--fault", "random"] if suite["plant"] == "cstr" else []
            code = main(["simulate", suite["plant"], "--runs", str(runs), "--steps", str(suite["steps"]), "--seed",
                         str(seed), "--policy", policy, "--out", str(folder), "--workers", "2", "--overwrite",
                         *extra, *(["--quiet"] if quiet else [])])
            if code:
                raise SystemExit(f"bench_accuracy: simulating {folder} failed")
        folders.append(folder)
    return folders


def run_config(budget: str, seed: int, split: int, context: int, steps: int | None, overrides: dict):
    """The budget's configuration for one seed and split; ``overrides`` {"model.FIELD": value, ...} on top."""
    from worldmodel.config import RunConfig, demo_config

    design = overrides.get("model.design", "anchored")  # the dreamer design keeps its own demo recipe
    cfg = demo_config(steps or 2000, seed, design) if budget == "demo" else RunConfig()
    steps = steps or cfg.train.steps
    train = dataclasses.replace(cfg.train, seed=seed, context=context, steps=steps, validate_every=steps,
                                checkpoint_every=steps)
    cfg = dataclasses.replace(cfg, train=train, data=dataclasses.replace(cfg.data, validation_fraction=0.15,
                                                                         split_seed=split))
    for section in ("model", "train"):
        fields = {k.split(".", 1)[1]: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()
                  if k.startswith(section + ".")}
        cfg = dataclasses.replace(cfg, **{section: dataclasses.replace(getattr(cfg, section), **fields)})
    return cfg


def parse_set(items: list[str]) -> dict:
    """['model.decoder_action=true', 'train.lr=1e-3'] -> {"model.decoder_action": True, "train.lr": 0.001}."""
    out = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or key.split(".", 1)[0] not in ("model", "train") or "." not in key:
            raise ValueError(f"--set expects model.FIELD=VALUE or train.FIELD=VALUE, got {item!r}")
        try:
            out[key] = json.loads(text)
        except json.JSONDecodeError:
            out[key] = text  # a bare word: a string setting such as recon_weighting=groups
    return out


TIMING = "bench_train.json"
"""Beside a run's checkpoint: how long its training took, so that a later call that only scores reports it."""


def train_one(data: list[Path], out: Path, cfg, again: bool, quiet: bool) -> tuple[float | None, bool]:
    """Train (unless a finished run is there); returns (the training wall time, s (None: not known), whether it
    trained now)."""
    from plants.files import write_json
    from worldmodel.results import cpu_model
    from worldmodel import checkpoint
    from worldmodel.data.loader import load
    from worldmodel.training.trainer import train

    ck = out / "checkpoint.pt"
    if ck.exists() and not again:
        state = checkpoint.load(ck)
        if int(state["step"]) == cfg.train.steps and checkpoint.run_config(state, ck) == cfg:
            timing = out / TIMING
            return (json.loads(timing.read_text())["wall_s"] if timing.exists() else None), False
    if out.exists():
        import shutil

        shutil.rmtree(out)
    t0 = time.perf_counter()
    train(load(data, cfg.data, cfg.train.seq), out, cfg, progress=not quiet, log=lambda s: None)
    wall = time.perf_counter() - t0
    write_json(out / TIMING, {"wall_s": wall, "cpu": cpu_model()})
    return wall, True


def recordings(report: dict) -> dict:
    """The report's runs, each read once: run path -> Recording."""
    from plants.recording import read

    return {run: read(run) for run in dict.fromkeys(w["run"] for w in report["data"]["windows"])}


def noise_free(report: dict, recs: dict, columns, context: int) -> np.ndarray | None:
    """(N, H, O) the recorded noise-free truth of every column over the report's windows where the plant records
    one (the reactor's /cstr/state field of the same name; NaN elsewhere), None for a noise-free plant. recs: the
    runs (:func:`recordings`)."""
    if report["data"]["plant"] != "cstr":
        return None
    out = []
    for w in report["data"]["windows"]:
        state = recs[w["run"]].channel("/cstr/state").data
        s = w["start"] + context
        cols = []
        for c in columns:
            field = state.get(c.field) if c.topic == "/cstr/sensors" else None
            v = np.full((HORIZON, c.size), np.nan) if field is None else np.asarray(field, np.float64)[s:s + HORIZON]
            cols.append(v.reshape(HORIZON, -1))
        out.append(np.concatenate(cols, 1))
    return np.stack(out)


SCORES, SCORES_VERSION = "scores.json", 5
"""The figures of one model, kept beside its checkpoint; bump the version when what score_one computes changes."""


def scored(ck: Path, data: list[Path], suite: dict, seed: int, fresh: list[Path] | None = None) -> dict:
    """:func:`score_one` (and with ``fresh`` campaigns, :func:`score_fresh` under "fresh"), or the figures it wrote
    beside this same checkpoint (its size and time, the horizon, samples, context, seed, the fresh campaigns and
    ``SCORES_VERSION`` all equal)."""
    from plants.files import write_json

    st = ck.stat()
    key = {"version": SCORES_VERSION, "checkpoint": [st.st_size, st.st_mtime_ns], "horizon": HORIZON,
           "samples": SAMPLES, "context": suite["context"], "seed": seed,
           "fresh": [list(c) for c in suite.get("fresh", [])] if fresh else None}
    path = ck.parent / SCORES
    try:
        kept = json.loads(path.read_text())
        if kept.get("key") == key:
            return kept["scores"]
    except (OSError, ValueError):
        pass
    scores = score_one(ck, data, suite, seed)
    if fresh:
        scores["fresh"] = score_fresh(ck, data, fresh, suite, seed)
    write_json(path, {"key": key, "scores": scores})
    return scores


def score_one(ck: Path, data: list[Path], suite: dict, seed: int) -> dict:
    """One model's figures: per reading NMSE curves of it and the baselines, coverage, plausibility, floor."""
    from plants.recording import Columns
    from worldmodel.data import readings
    from worldmodel.evaluation.evaluate import EvalConfig, evaluate
    from worldmodel import checkpoint

    cfg = EvalConfig(context=suite["context"], horizon=HORIZON, samples=SAMPLES, seed=seed)
    report, arrays = evaluate([("model", ck)], data, cfg, progress=False, warn=lambda s: None)
    models, fitted = report["models"], arrays["readings"]
    names = [r.name for r in fitted]
    arx = arrays["arx"]
    out = {"readings": names, "nmse": {m: {n: models[m]["readings"][n]["nmse"]["mean"] for n in names}
                                       for m in ("persistence", arx, "model")},
           "mean": {m: models[m]["nmse"]["mean"] for m in ("persistence", arx, "model")},
           "coverage_90": {n: models["model"]["samples"]["readings"][n]["coverage_90"] for n in names},
           "filtering": models["model"]["filtering"]}
    std = np.asarray(checkpoint.load(ck)["normalisation"]["obs_std"], np.float64)
    median = np.median(arrays["latent"]["model"], 0)
    columns = Columns.of(checkpoint.load(ck)["data"]["columns"])
    recs = recordings(report) if report["data"]["plant"] == "cstr" else {}
    truth = noise_free(report, recs, columns, suite["context"])
    truth = arrays["truth"] if truth is None else truth
    ours = readings.step_change(median, fitted, std).mean(0)
    with np.errstate(invalid="ignore"):
        theirs = readings.step_change(truth, fitted, std).mean(0)
    out["step_change"] = {n: [float(a), None if not np.isfinite(b) else float(b)] for n, a, b in zip(names, ours,
                                                                                                      theirs)}
    if report["data"]["plant"] == "cstr":
        from prediction_floor import physics_forecasts

        preds, ftruth, _ = physics_forecasts(report, columns)
        err = readings.squared_error(preds["known"], ftruth, fitted, std)  # (N, H, R)
        runs = arrays["runs"]
        from worldmodel.evaluation.metrics import per_run

        by_reading = per_run(err, runs).mean(0)  # (H, R)
        out["floor"] = by_reading.mean(-1).tolist()
        out["floor_readings"] = {n: by_reading[:, j].tolist() for j, n in enumerate(names)}
        normal = normal_windows(report, recs, suite["context"])
        if normal.any():
            out["normal_windows"] = [int(normal.sum()), len(normal)]
            out["nmse_normal"] = {}
            for m in ("persistence", arx, "model"):
                e = per_run(readings.squared_error(arrays["points"][m][normal], arrays["truth"][normal], fitted, std),
                            runs[normal]).mean(0)  # (H, R)
                out["nmse_normal"][m] = {n: e[:, j].tolist() for j, n in enumerate(names)}
    return out


def score_fresh(ck: Path, data: list[Path], fresh: list[Path], suite: dict, seed: int) -> dict:
    """The model on campaigns of its suite's recipe under other seeds, every run held out (4 windows per run, as
    ``evaluate``): {"runs", "windows", "nmse" {model: {reading: (H,)}} for the model, persistence and ARX (fitted
    on the model's own training split, as ``evaluate`` fits it), "coverage_90" {reading: (H,)}}, each the mean
    over runs. Seven held-out runs decide a verdict by two or three fault windows; these campaigns have 48."""
    from plants.recording import Columns
    from worldmodel.data import readings
    from worldmodel.evaluation.baselines import persistence
    from worldmodel.evaluation.evaluate import EvalConfig, fit_arx, model_predictions
    from worldmodel import checkpoint
    from worldmodel.checkpoint import load_model
    from worldmodel.data.loader import load
    from worldmodel.evaluation.metrics import per_run, reading_coverage
    from worldmodel.evaluation.openloop import window_arrays, windows

    model, state = load_model(ck)
    run_cfg = checkpoint.run_config(state, ck)
    own = load(data, run_cfg.data, run_cfg.train.seq)
    other = load(fresh, run_cfg.data, run_cfg.train.seq)
    runs_ = other.train + other.val
    C = suite["context"]
    cfg = EvalConfig(context=C, horizon=HORIZON, samples=SAMPLES, seed=seed)
    std = model.obs_std.cpu().numpy().astype(np.float64)
    fitted = readings.fit(Columns.of(state["data"]["columns"]), [ep.obs for ep in own.train],
                          model.obs_mean.cpu().numpy(), std)
    arx, _ = fit_arx(own, cfg, C)
    wins = windows(runs_, C + HORIZON, cfg.windows_per_run)
    runs = np.array([i for i, _ in wins])
    obs, act = window_arrays(runs_, wins, C + HORIZON)
    truth = obs[:, C:].astype(np.float64)
    point, samples, *_ = model_predictions(model, obs, act, cfg, C)
    points = {"persistence": persistence(obs, C, HORIZON), f"arx({arx.p},{arx.q})": arx.predict(obs, act, C, HORIZON),
              "model": point}
    names = [r.name for r in fitted]
    out = {"runs": len(runs_), "windows": len(wins), "nmse": {}}
    for m, p in points.items():
        e = per_run(readings.squared_error(np.asarray(p, np.float64), truth, fitted, std), runs).mean(0)  # (H, R)
        out["nmse"][m] = {n: e[:, j].tolist() for j, n in enumerate(names)}
    cov = per_run(reading_coverage(samples, truth, fitted, std, 0.9), runs).mean(0)
    out["coverage_90"] = {n: cov[:, j].tolist() for j, n in enumerate(names)}
    return out


def normal_windows(report: dict, recs: dict, context: int) -> np.ndarray:
    """(N,) bool: the windows of the report whose run has no fault and no runaway before the horizon's end."""
    out = []
    for w in report["data"]["windows"]:
        rec = recs[w["run"]]
        end_s = (w["start"] + context + HORIZON) * rec.sample_period_s
        out.append(not any(e.get("kind") in ("fault", "runaway") and e["t_s"] < end_s for e in rec.events))
    return np.asarray(out)


def targets(suite: dict, seeds: list[dict]) -> tuple[list[str], bool]:
    """Pass/fail lines of every target on the mean over seeds, and whether all pass."""
    names, arx = seeds[0]["readings"], [m for m in seeds[0]["nmse"] if m.startswith("arx")][0]
    mean = lambda key, m, n: np.mean([s[key][m][n] for s in seeds], 0)  # noqa: E731
    first, lines, ok = suite["first"], [], True
    for n in names:
        model = mean("nmse", "model", n)
        best = np.minimum(mean("nmse", "persistence", n), mean("nmse", arx, n))
        noise = best[0] >= NOISE_LEVEL  # noise around a setpoint (the coolant flow): within 5 % everywhere

        def slack(h):
            return SLACK if noise else (SHORT_SLACK if h <= SHORT else 1.0)

        bad = [h for h in range(first, HORIZON + 1) if not model[h - 1] <= slack(h) * best[h - 1]]
        short = n.rsplit(".", 1)[-1]
        lines.append(f"beats best baseline, {short}: " + ("PASS" if not bad else
                     f"FAIL at {len(bad)} of {HORIZON - first + 1} horizons (first h{bad[0]}: {model[bad[0] - 1]:.4g} "
                     f"vs {best[bad[0] - 1]:.4g}, allowed x{slack(bad[0]):g})"))
        ok &= not bad
        if all(s.get("filtering") for s in seeds):  # the posterior's reconstruction, o_t in hand, vs ARX one step
            rec = np.mean([s["filtering"]["reconstruction"][n] for s in seeds])
            one = np.mean([s["filtering"]["arx_one_step"][n] for s in seeds])
            good = rec <= one
            lines.append(f"reconstruction, {short}: {'PASS' if good else 'FAIL'} ({rec:.4g} vs ARX's one-step "
                         f"{one:.4g}, x{rec / one:.2f})")
            ok &= good
        cov = np.mean([s["coverage_90"][n] for s in seeds], 0)
        at = [cov[h - 1] for h in (1, 10, 50)]
        good = all(0.85 <= c <= 0.95 for c in at)
        lines.append(f"calibration 90 %, {short}: {'PASS' if good else 'FAIL'} (h1/10/50: "
                     + "/".join(f"{c:.2f}" for c in at) + ")")
        ok &= good
        ratio = [s["step_change"][n][0] / s["step_change"][n][1] for s in seeds if s["step_change"][n][1]]
        if ratio:
            good = float(np.mean(ratio)) <= 1.5
            lines.append(f"plausibility, {short}: {'PASS' if good else 'FAIL'} (imagined median's step change "
                         f"{np.mean(ratio):.2f} x the noise-free truth's)")
            ok &= good
    if all("nmse_normal" in s for s in seeds):  # the windows that are not decided by a fault or a runaway
        k, n_all = seeds[0]["normal_windows"]
        for n in names:
            lines.append(_beats_aside(f"on the {k} of {n_all} windows without a fault or runaway up to h{HORIZON}",
                                      n, [s["nmse_normal"] for s in seeds], arx, first))
    if all("fresh" in s for s in seeds):  # the same targets on a fresh campaign, 48 runs held out
        fr = [s["fresh"] for s in seeds]
        where = f"on a fresh campaign ({fr[0]['runs']} runs, {fr[0]['windows']} windows)"
        for n in names:
            lines.append(_beats_aside(where, n, [f["nmse"] for f in fr], arx, first))
            short = n.rsplit(".", 1)[-1]
            cov = np.mean([f["coverage_90"][n] for f in fr], 0)
            at = [cov[h - 1] for h in (1, 10, 50)]
            lines.append(f"(not a target) {where}, calibration 90 %, {short}: "
                         f"{'PASS' if all(0.85 <= c <= 0.95 for c in at) else 'FAIL'} (h1/10/50: "
                         + "/".join(f"{c:.2f}" for c in at) + ")")
    if "floor" in seeds[0]:  # issue 17's target, not issue 26's: reported, not counted
        floor = np.mean([s["floor"] for s in seeds], 0)
        model, linear = np.mean([s["mean"]["model"] for s in seeds], 0), np.mean([s["mean"][arx] for s in seeds], 0)
        for h in (20, 50):
            closed = (linear[h - 1] - model[h - 1]) / (linear[h - 1] - floor[h - 1])
            lines.append(f"(not a target) floor gap closed at h{h}: {100 * closed:.0f} % (ARX "
                         f"{linear[h - 1]:.4f}, model {model[h - 1]:.4f}, physics {floor[h - 1]:.4f})")
    return lines, ok


def _beats_aside(where: str, n: str, curves: list[dict], arx: str, first: int) -> str:
    """The "beats best baseline" line of reading n, not counted, on other windows than the targets': curves, per
    seed, {model: {reading: (H,)}} of the model, persistence and ARX."""
    mean = lambda m: np.mean([c[m][n] for c in curves], 0)  # noqa: E731
    model, best = mean("model"), np.minimum(mean("persistence"), mean(arx))
    slack = lambda h: SLACK if best[0] >= NOISE_LEVEL else (SHORT_SLACK if h <= SHORT else 1.0)  # noqa: E731
    bad = [h for h in range(first, HORIZON + 1) if not model[h - 1] <= slack(h) * best[h - 1]]
    return (f"(not a target) {where}, beats best baseline, {n.rsplit('.', 1)[-1]}: " + ("PASS" if not bad else
            f"FAIL at {len(bad)} horizons (first h{bad[0]}: {model[bad[0] - 1]:.4g} vs {best[bad[0] - 1]:.4g}); "
            f"h{HORIZON} {model[-1]:.4g} vs {best[-1]:.4g}"))


def table(seeds: list[dict], shown=(1, 5, 20, 50)) -> str:
    names, arx = seeds[0]["readings"], [m for m in seeds[0]["nmse"] if m.startswith("arx")][0]
    head = f"{'reading':<26}{'model':<14}" + "".join(f"{'h' + str(h):>18}" for h in shown)
    lines = [head]
    for n in names + ["mean of readings"]:
        label = n.rsplit(".", 1)[-1] if n != "mean of readings" else n
        if "floor" in seeds[0]:  # the reactor's physics forecast with known disturbances: no seed, one curve
            floor = seeds[0]["floor"] if n == "mean of readings" else seeds[0]["floor_readings"][n]
            lines.append(f"{label:<26}{'physics floor':<14}" + "".join(f"{floor[h - 1]:>18.4f}" for h in shown))
            label = ""
        for i, m in enumerate(("persistence", arx, "model")):
            curves = np.array([s["mean"][m] if n == "mean of readings" else s["nmse"][m][n] for s in seeds])
            cells = []
            for h in shown:
                v = curves[:, h - 1]
                cells.append(f"{v.mean():.4f} ± {v.std(ddof=1):.4f}" if m == "model" and len(v) > 1 else
                             f"{v.mean():.4f}")
            lines.append(f"{label if i == 0 else '':<26}{m:<14}" + "".join(f"{c:>18}" for c in cells))
        per_seed = [s["mean"]["model"] if n == "mean of readings" else s["nmse"]["model"][n] for s in seeds]
        lines.append(f"{'':<26}{'  per seed':<14}" + "".join(
            f"{'/'.join(f'{c[h - 1]:.3f}' for c in per_seed):>18}" for h in shown))
    return "\n".join(lines)


def main() -> int:
    from worldmodel.results import add_flag, code, cpu_model, write_section

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--suites", default="reactor,reactor-b,cartpole,walker", help="comma-separated suites")
    ap.add_argument("--seeds", type=int, default=3, help="training seeds 0..N-1")
    ap.add_argument("--budget", choices=("demo", "default"), default="demo",
                    help="the demo's small model, or worldmodel train's defaults")
    ap.add_argument("--train-steps", type=int, default=None, help="optimiser steps (default: the budget's)")
    ap.add_argument("--out", type=Path, default=ROOT / "recordings" / "bench-accuracy")
    ap.add_argument("--set", nargs="+", default=[], metavar="SECTION.FIELD=VALUE",
                    help="configuration on top of the budget's, e.g. model.prior_recon=1 (an ablation; its runs go "
                         "to their own folders)")
    ap.add_argument("--again", action="store_true", help="retrain runs that finished")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    add_flag(ap)
    args = ap.parse_args()
    try:
        overrides = parse_set(args.set)
        run_config(args.budget, 0, 0, 16, args.train_steps, overrides)  # unknown fields, invalid values
    except (TypeError, ValueError) as exc:
        print(f"bench_accuracy: {exc}", file=sys.stderr)
        return 2
    variant = args.budget + "".join(f"_{k.split('.', 1)[1]}-{v}" for k, v in sorted(overrides.items()))
    unknown = [s for s in args.suites.split(",") if s not in SUITES]
    if unknown or args.seeds < 1:
        print(f"bench_accuracy: unknown suite {unknown[0]!r}; choose from {', '.join(SUITES)}" if unknown else
              "bench_accuracy: --seeds must be >= 1", file=sys.stderr)
        return 2
    started, results, sections, all_ok = time.perf_counter(), {}, [], True
    for name in args.suites.split(","):
        suite = SUITES[name]
        data = simulate(suite, args.out / name / "data", args.quiet)
        fresh = simulate(suite, args.out / name / "fresh", args.quiet, "fresh") if suite.get("fresh") else None
        for split in suite["splits"]:
            seeds, wall, trained = [], [], []
            for seed in range(args.seeds):
                cfg = run_config(args.budget, seed, split, suite["context"], args.train_steps, overrides)
                run = args.out / name / f"split-{split}" / f"{variant}-seed-{seed}"
                w, now = train_one(data, run, cfg, args.again, args.quiet)
                wall.append(w)
                trained.append(now)
                seeds.append(scored(run / "checkpoint.pt", data, suite, seed, fresh))
            lines, ok = targets(suite, seeds)
            all_ok &= ok
            key = f"{name} split {split}"
            results[key] = {"seeds": seeds, "targets": lines, "pass": ok, "train_wall_s": wall,
                            "trained_now": trained}
            text = f"{key}: normalised MSE, mean ± std over {args.seeds} seeds\n{table(seeds)}\n" + "\n".join(lines)
            print(text, flush=True)
            sections.append(f"#### {key}\n\n" + code(text))
    wall = time.perf_counter() - started
    walls = [w for r in results.values() for w in r["train_wall_s"] if w is not None]
    now = sum(f for r in results.values() for f in r["trained_now"])
    total = sum(len(r["train_wall_s"]) for r in results.values())
    summary = (f"{'all targets met' if all_ok else 'targets not met'}; this call {wall / 60:.1f} min on "
               f"{cpu_model()} ({variant}{', ' + str(args.train_steps) + ' steps' if args.train_steps else ''}), "
               f"{now} of {total} models trained in it, the others found trained; training "
               + (f"took {np.median(walls):.0f} s per model (median of {len(walls)}), {sum(walls) / 60:.1f} min "
                  f"in all" if walls else "time not recorded"))
    print(summary)
    args.out.mkdir(parents=True, exist_ok=True)
    from plants.files import write_json

    write_json(args.out / f"accuracy-{variant}.json", {"budget": args.budget, "overrides": overrides,
                                                       "train_steps": args.train_steps,
                                            "seeds": args.seeds, "wall_s": wall, "results": results})
    if args.results:
        body = (f"The model per reading against persistence and ARX ({args.budget} budget, {args.seeds} training "
                f"seeds, `worldmodel evaluate --samples {SAMPLES}`, horizon {HORIZON}); {summary}.\n\n"
                + "\n\n".join(sections))
        section = "-".join(["accuracy", *(f"{k.split('.', 1)[1]}-{v}" for k, v in sorted(overrides.items()))])
        section = "".join(c if c.isalnum() or c == "-" else "-" for c in section.lower().replace("_", "-"))
        print(f"wrote section {section} of {write_section(section, body, args.results)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
