"""Fault detection on the reactor: the world model's calibrated surprise monitor against PCA T^2 / SPE, dynamic PCA
and one-step prediction residuals (ARX and the world model's own), all at the same false-alarm rate.

    python examples/fault_detection.py [--out recordings/fault-detection] [--train-steps 8000] [--reuse]
                                       [--results [FILE]]   (the table into docs/results.md)

Every run is closed-loop operation: PI temperature control with set-points 315-335 K (up to the plant's default
345 K a quarter of the fault-free runs ignite, which would make ignition part of "normal"). Most of the time goes
to training; ``--reuse`` rescores with the recordings and the model found in OUT.

The model gives every channel the same share of the reconstruction loss (``--recon-weighting groups``): with the
default per-dimension weighting the 128-wavelength spectrum outweighs the five scalar readings 25 to 1, and the
model reconstructs the reactor temperature less well. Its learning rate decays along a cosine
(``--lr-schedule cosine``), for finer reconstructions. Fewer ``--train-steps`` train faster, at the risk of a
false-alarm rate over the target on the normal test runs.

The thresholds are calibrated on the 20 held-out training runs and ``--calibration-runs`` (40) more normal runs
that no model was trained on: a 99th percentile of a smoothed statistic over 20 runs alone rests on a handful of
excursions. What each of these choices measured, and the detection tables (``--results``), are in docs/results.md.

1. Simulates normal runs (no faults) for training and calibration, separate normal runs for the false-alarm rate,
   and fault scenarios: every fault kind x two magnitudes (the ends of its default range) x ``--onsets`` random
   onsets (drawn with the seed, uniform in 20-70 % of the run); stuck_valve has no magnitude: 2 x onsets runs.
   Every fault run also gets a fault-free twin (OUT/fault-free: the same run without the fault, same noise).
2. Trains a world model on the normal training runs (or reuses ``--checkpoint``), calibrates the monitor on the
   held-out normal runs and the calibration runs (stored in the checkpoint), and fits the baselines on the
   training runs; every threshold is set on the same calibration runs to the same false-alarm rate.
3. Scores every test run, prints the table (detection rate, mean delay, false-alarm rate) and the targets, and
   writes OUT/fault_detection.json and OUT/fault_detection.png. The table's last column is the detectability
   bound (``detection.detectability``): from each fault run and its twin, the share of post-onset samples that
   even a detector knowing the fault-free readings could flag at the same false-alarm rate.
4. The trade-off (``monitoring.study.tradeoff``, the ARL curve; ``--no-curve`` skips it): the world model's monitor,
   the EKF and ARX CUSUMs, PCA T^2 / SPE and dynamic PCA T^2 / SPE, each calibrated in alarm episodes per day as
   the monitor calibrates (``monitoring.tail``; the monitor's episodes: merge gap, minimum duration, hours on the
   recordings' clock) to every budget of ``--budgets`` on the
   calibration runs and enough more fault-free runs (OUT/normal-curve) for ``--curve-hours`` of normal operation,
   then judged honestly on the fault runs (share detected within 2 min, abrupt, or 20 min, slow; median delay)
   and on held-out normal operation (the normal test runs, the fault runs before onset, and OUT/normal-heldout up
   to ``--heldout-hours``): OUT/fault_curve.png, OUT/fault_curve.csv and OUT/fault_curve.json.
5. The targets at 1 false alarm a day (``tradeoff.targets``): on >= 200 h of held-out normal operation at most 1
   episode a day (upper 95 % bound <= 2); abrupt faults detected in >= 95 % of runs within 2 min, slow ones in
   >= 80 % within 20 min, the stuck valve in its runs whose bound flags at least half their post-onset samples;
   median delays <= half the best classical detector's. Beside each share, the bound's: the share of runs in which
   a detector knowing the fault-free readings (``detection.detectability`` at 1 flagged sample a day) reaches 1/2
   within the deadline. The runs are made by ``fault_runs.py``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

from plants.reactor import faults, policies
from plants.files import write_json
from plants.provenance import versions
from plants.recording import RecordingError, read
from worldmodel import progress
from worldmodel.config import (LR_SCHEDULES, OBS_LOSSES, RECON_WEIGHTINGS, STOCHASTIC_KINDS, DataConfig, ModelConfig,
                               RunConfig, TrainConfig)
from worldmodel.data.loader import load
from worldmodel.errors import CheckpointError, DataError, TrainError
from worldmodel.monitoring import episodes as E, innovation, parity as Par, shift as S
from worldmodel.monitoring.study import detection, detectors as B, tradeoff
from worldmodel.monitoring.study.ekf import ReactorEKF
from worldmodel.checkpoint import VERSIONS
from worldmodel.monitoring.calibration import calibrate_model, run_hours, store_calibration
from worldmodel.monitoring.filter import TERMS, MonitorConfig, fields_of, trace_run
from worldmodel.monitoring.batch import trace_runs
from worldmodel.monitoring.score import corrected, innovations, score_run, smooth, standardised
from worldmodel.monitoring.threshold import threshold
from worldmodel.checkpoint import load_model
from worldmodel.training.trainer import train

from fault_runs import arrays, campaign_config, fault_effect, more_normal, simulate_all


def model_config(args) -> RunConfig:
    w = args.deter
    return RunConfig(ModelConfig(deter=w, hidden=w, embed=w, encoder_units=w, decoder_units=w,
                                 stochastic=args.stochastic, stoch=args.stoch, classes=args.classes,
                                 obs_loss=args.obs_loss, recon_weighting=args.recon_weighting,
                                 kl_dyn=args.kl_dyn, kl_rep=args.kl_rep),
                     DataConfig(validation_fraction=args.validation_fraction),
                     TrainConfig(steps=args.train_steps, batch=16, seq=64, lr=args.lr, warmup=100, seed=args.seed,
                                 lr_schedule=args.lr_schedule,
                                 validate_every=max(1, args.train_steps // 4), checkpoint_every=250, context=16))


WM = ("wm_surprise", "wm_cusum", "wm_combined", "wm_parity")
"""The world model's candidates: the monitor's surprise terms (its smoothed surprise and shift statistic), the
CUSUM of its normalised one-step innovations (``monitoring.innovation``), both (every statistic at one quantile
level), and both with the CUSUMs of the parity residuals among the readings (``monitoring.parity``)."""
CLASSICAL = ("ekf_cusum", "arx_cusum", "pca_t2", "pca_spe", "dpca_t2", "dpca_spe")
"""The classical detectors of the trade-off curve: the same CUSUM on the innovations of an extended Kalman filter
on the reactor's equations (``study.ekf``: nominal physics, the disturbances' statistics) and on an ARX's one-step
residuals; PCA, DPCA."""
CURVE = WM + CLASSICAL
"""The detectors of the trade-off curve."""


def wm_statistics(trace, cal, fields) -> list[np.ndarray]:
    """The monitor's statistics, each with its own threshold: the smoothed score (with the surprise terms) and
    the shift statistic (with that term); the monitor flags a step where either is over its threshold."""
    out = []
    if {"kl", "nll"} & set(cal.config.terms):
        out.append(smooth(standardised(trace, cal, fields)[0], cal.config))
    if cal.shift is not None:
        out.append(S.statistic(cal.shift, corrected(trace, cal.gain), cal.config.warmup))
    if cal.cusum is not None:
        out.append(innovation.statistic(cal.cusum, innovations(trace, cal), cal.config.warmup))
    return out


def curve_run(path: Path, rec, describe: dict, stats: dict[str, list[np.ndarray]]) -> tradeoff.Run:
    """A judged run of the curve: its fault, its clock (the recording's stamps, seconds) and its statistics."""
    sc = detection.scenario_of(rec)
    n = len(next(iter(stats.values()))[0])
    t_s = rec.channel(describe["obs_topics"][0]).t_ns[:n] / 1e9
    return tradeoff.Run(path.name, sc.kind, sc.magnitude, None if sc.normal else sc.onset_min * 60, t_s,
                        rec.sample_period_s, stats)


def normal_hours(run: tradeoff.Run, warmup: int) -> float:
    """Hours of normal operation of a judged run: after the warm-up, up to its onset."""
    end = run.t_s[-1] + run.sample_period_s if run.onset_s is None else run.onset_s
    return max(0.0, end - run.t_s[min(warmup, len(run.t_s) - 1)]) / 3600.0


def targets_at(budgets: list[float], at: float, rows, cals, judged, day_bound: dict[str, dict], warmup: int,
               mcfg, goal: float | None = None) -> dict[str, list[dict]]:
    """``tradeoff.targets`` of each world-model detector (``WM``) at budget ``at`` (one of ``budgets``; the
    held-out false alarms judged against ``goal`` where ``at`` is a margin below it), against the classical ones:
    the stuck valve judged on its runs whose bound at that budget flags at least half their post-onset samples; per
    kind the share of runs whose bound reaches 1/2 within the deadline."""
    sv = [r for r in judged if r.name in day_bound and r.kind == "stuck_valve"
          and day_bound[r.name]["post_flagged"] >= 0.5 * max(1, day_bound[r.name]["post_samples"])]
    k = list(budgets).index(at)
    detectable = {d: tradeoff.judge(sv, {d: [cals[d][k]], "ekf_cusum": [cals["ekf_cusum"][k]]}, [at], warmup,
                                    mcfg.merge_gap, mcfg.min_duration) if sv else [] for d in WM}
    reachable = {}
    for kind in {d["kind"] for d in day_bound.values()}:
        these = [d for d in day_bound.values() if d["kind"] == kind]
        reachable[kind] = float(np.mean([tradeoff.in_time(d) for d in these]))
    return {d: tradeoff.targets(rows, at, d, list(CLASSICAL), 200.0, detectable[d], reachable, goal,
                                [c for c in CLASSICAL if c != "ekf_cusum"], anchor="ekf_cusum") for d in WM}


def trade_off(args, out: Path, model, ekf, mcfg, describe, val, cal_stats, judged, statistics, stats_of,
              day_bound: dict[str, dict]) -> dict:
    """The curve: calibration runs (``val``, their curve statistics ``cal_stats``) topped up with fresh fault-free
    runs to --curve-hours, held-out normal operation (``judged``: the test runs) to --heldout-hours; every
    detector of CURVE calibrated to every budget and judged; then the targets at the budget nearest 1 a day, beside
    the detectability bound of every fault run at that budget (``day_bound``, by run name). Writes
    OUT/fault_curve.{csv,json,png}; returns {"rows", "targets", "hours", "heldout_hours", "text"}."""
    w = args.warmup
    hours = float(sum(run_hours(val, w)))
    per_run = hours / max(1, len(val))
    topped = [("normal-curve", args.seed + 4, args.curve_hours - hours),
              ("normal-heldout", args.seed + 5, args.heldout_hours - sum(normal_hours(r, w) for r in judged))]
    for name, seed, missing in topped:
        paths = more_normal(args, out, name, seed, math.ceil(missing / per_run - 1e-9) if missing > 0 else 0)
        for k in progress.bar(range(0, len(paths), 32), desc=name):  # 32 at a time: the traces are large
            recs = [read(p) for p in paths[k:k + 32]]
            runs = [arrays(r, describe) for r in recs]
            nus = ekf.run_innovations(runs)
            for p, r, (obs, act), trace, nu in zip(paths[k:k + 32], recs, runs, trace_runs(model, runs, mcfg), nus):
                st = stats_of(statistics(obs, act, trace, nu), trace)
                if name == "normal-curve":
                    cal_stats.append(st)
                    t_ns = r.channel(describe["obs_topics"][0]).t_ns[:len(obs)]
                    hours += E.operation_hours(len(obs), r.sample_period_s, w, t_ns)
                else:
                    judged.append(curve_run(p, r, describe, st))
    stats = {d: [[s[d][k] for s in cal_stats] for k in range(len(cal_stats[0][d]))] for d in CURVE}
    at = min(args.budgets, key=lambda b: abs(math.log(b)))
    budgets, margins = list(args.budgets), {}  # confidence -> the budget below ``at`` that it calibrates to
    for p in args.held_out_confidence:
        try:
            margins[p] = round(E.margin_rate(at, p, hours, args.heldout_hours), 4)
        except ValueError as exc:  # too few held-out hours for the target to allow one episode
            print(f"no margin for held-out confidence {p:g}: {exc}")
            continue
        budgets += [] if margins[p] in budgets else [margins[p]]
    cals = tradeoff.calibrate_detectors(stats, hours, budgets, w, mcfg.merge_gap, mcfg.min_duration)
    rows = tradeoff.judge(judged, cals, budgets, w, mcfg.merge_gap, mcfg.min_duration)
    held = sum(normal_hours(r, w) for r in judged)
    faults = sum(r.onset_s is not None for r in judged)
    text = [f"trade-off: thresholds calibrated on {len(cal_stats)} normal runs ({hours:.0f} h after the warm-ups), "
            f"false alarms counted on {held:.0f} h of held-out normal operation ({len(judged) - faults} normal runs "
            f"and {faults} fault runs before onset); episodes: flags {mcfg.merge_gap} steps apart merged, at least "
            f"{mcfg.min_duration} step(s) long; * marks a rate whose 95 % upper bound is over twice the budget",
            "share detected within the deadline, % / median delay, min (- where more than half are missed):",
            tradeoff.markdown(rows)]
    text.append(f"at {at:g} false alarm(s) per day: the world model's detectors against the best of "
                f"{', '.join(CLASSICAL)}")
    for kind in tradeoff.kinds_of(rows):
        ours = "".join(f" {d} {tradeoff._cell(tradeoff.best(rows, at, kind, [d])):>12}" for d in WM)
        ref = tradeoff.best(rows, at, kind, list(CLASSICAL))
        text.append(f"  {kind:<16}{ours}   {ref['detector'] if ref else '-':<9} {tradeoff._cell(ref):>12}")
    goals = targets_at(budgets, at, rows, cals, judged, day_bound, w, mcfg)
    for d in WM:
        text += [f"targets at {at:g} false alarm(s) per day ({d}); bound: the share of runs in which a detector "
                 f"knowing the fault-free readings reaches 1/2 within the deadline, at {at:g} flagged sample(s) a "
                 f"day", *tradeoff.format_targets(goals[d])]
    k = budgets.index(at)
    by_mag = tradeoff.by_magnitude(judged, {d: [cals[d][k]] for d in WM + ("ekf_cusum",)}, at, day_bound, w,
                                   mcfg.merge_gap, mcfg.min_duration, anchor="ekf_cusum")
    text += ["per fault kind and magnitude at 1 false alarm a day: runs detected within the deadline, % (bound: "
             "the share whose detectability bound reaches 1/2 within it; 'not revealed' where the bound misses "
             "some runs, 'ekf_cusum misses' where the EKF does)", by_mag["text"]]
    margin_goals = {}
    for p, b in margins.items():
        margin_goals[str(p)] = {"calibrated_per_day": b, "targets": targets_at(budgets, b, rows, cals, judged,
                                                                              day_bound, w, mcfg, goal=at)}
        for d in WM:
            text += [f"targets at {at:g} false alarm(s) per day, calibrated at {b:g} (held-out confidence {p:g}; "
                     f"{d})", *tradeoff.format_targets(margin_goals[str(p)]["targets"][d])]
    tradeoff.write_csv(out / "fault_curve.csv", rows)
    write_json(out / "fault_curve.json", {"rows": rows, "targets": goals, "margin_targets": margin_goals,
                                          "by_magnitude": by_mag["rows"],
                                          "calibration_runs": len(cal_stats), "calibration_hours": hours,
                                          "heldout_hours": held, "budgets": budgets,
                                          "merge_gap": mcfg.merge_gap, "min_duration": mcfg.min_duration})
    tradeoff.write_png(out / "fault_curve.png", rows,
                       f"reactor: detection against false alarms per day (calibrated on {hours:.0f} normal hours, "
                       f"false alarms counted on {held:.0f} held-out hours; {faults} fault runs)")
    return {"rows": rows, "targets": goals, "hours": hours, "heldout_hours": held, "text": text}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("recordings/fault-detection"))
    ap.add_argument("--checkpoint", type=Path, default=None, help="use this trained model instead of training one")
    ap.add_argument("--reuse", action="store_true", help="keep recordings and the model found in OUT")
    ap.add_argument("--train-runs", type=int, default=80, help="normal runs for training and calibration (80)")
    ap.add_argument("--validation-fraction", type=float, default=0.25, help="of them, held out to calibrate (0.25)")
    ap.add_argument("--calibration-runs", type=int, default=40,
                    help="more normal runs, never trained on, that calibrate the thresholds with the held-out ones (40)")
    ap.add_argument("--test-normal-runs", type=int, default=20, help="normal runs for the false-alarm rate (20)")
    ap.add_argument("--onsets", type=int, default=4, help="random onsets per fault kind and magnitude (4)")
    ap.add_argument("--kinds", nargs="+", default=list(faults.KINDS), choices=list(faults.KINDS))
    ap.add_argument("--steps", type=int, default=600, help="samples per run, 0.1 min each (600)")
    ap.add_argument("--policy", default="pi", choices=policies.KINDS + ("mixed",),
                    help="coolant policy of every run (default pi: closed-loop temperature control)")
    ap.add_argument("--setpoint-low", type=float, default=315.0, help="PI set-points from (K, default 315)")
    ap.add_argument("--setpoint-high", type=float, default=335.0,
                    help="PI set-points up to (K, default 335; at 345 a quarter of the normal runs ignite)")
    ap.add_argument("--train-steps", type=int, default=8000)
    ap.add_argument("--lr", type=float, default=3e-4,
                    help="learning rate (3e-4, the demo's for the anchored design; 1e-3 was this example's before it)")
    ap.add_argument("--deter", type=int, default=128, help="deter = hidden = embed = layer width (128)")
    ap.add_argument("--stochastic", default="categorical", choices=STOCHASTIC_KINDS,
                    help="the model's stochastic state (categorical)")
    ap.add_argument("--stoch", type=int, default=16)
    ap.add_argument("--classes", type=int, default=16)
    ap.add_argument("--obs-loss", default="symlog_mse", choices=OBS_LOSSES,
                    help="reconstruction loss of the model (symlog_mse)")
    ap.add_argument("--recon-weighting", default="groups", choices=RECON_WEIGHTINGS,
                    help="how the channels share the reconstruction loss (groups: alike)")
    ap.add_argument("--lr-schedule", default="cosine", choices=LR_SCHEDULES,
                    help="learning rate after the warm-up (cosine)")
    ap.add_argument("--kl-dyn", type=float, default=ModelConfig.kl_dyn, help="KL balancing: dynamics weight")
    ap.add_argument("--kl-rep", type=float, default=ModelConfig.kl_rep, help="KL balancing: representation weight")
    ap.add_argument("--false-alarm-rate", type=float, default=0.01)
    ap.add_argument("--smoothing", default="ewma", choices=("ewma", "cusum", "none"))
    ap.add_argument("--combine", default="max", choices=("max", "sum"), help="terms -> score (max)")
    ap.add_argument("--alpha", type=float, default=0.2)
    ap.add_argument("--shift-lambda", type=float, default=MonitorConfig.shift_lambda,
                    help="EWMA weight of the newest residual in the monitor's shift term")
    ap.add_argument("--terms", nargs="+", default=["kl", "nll", "shift"], choices=TERMS,
                    help="wm_surprise's terms (kl nll shift: the monitor before the innovation term; wm_combined "
                         "adds it, wm_parity the parity term too: the monitor's default)")
    ap.add_argument("--cusum-k", type=float, default=innovation.ALLOWANCE,
                    help="the innovation CUSUMs' allowance, standard deviations (0.5: quickest for 1-sigma shifts)")
    ap.add_argument("--cusum-thresholds", choices=("features", "scaled"), default="features",
                    help="the curve's CUSUM detectors: every feature its own threshold at one quantile level "
                         "(features), or one threshold on the largest CUSUM over its feature's 1 - "
                         "--false-alarm-rate quantile on the calibration runs (scaled)")
    ap.add_argument("--cusum-clip", type=float, default=float("inf"),
                    help="winsorise the CUSUMs' standardised innovations to +-this (inf: not)")
    ap.add_argument("--warmup", type=int, default=30, help="steps at each run's start never flagged (30)")
    ap.add_argument("--lags", type=int, default=2, help="DPCA lags (2)")
    ap.add_argument("--pca-variance", type=float, default=0.95, help="PCA: share of variance kept (0.95)")
    ap.add_argument("--no-curve", action="store_true", help="skip the trade-off curve")
    ap.add_argument("--budgets", nargs="+", type=float, default=list(tradeoff.BUDGETS),
                    help="the curve's false alarm budgets, episodes per day (0.1 ... 100)")
    ap.add_argument("--curve-hours", type=float, default=200.0,
                    help="normal operation the curve's thresholds are calibrated on, hours (200: enough for 1 a day;"
                         " more fault-free runs are simulated to reach it)")
    ap.add_argument("--heldout-hours", type=float, default=200.0,
                    help="held-out normal operation that measures the curve's false alarms, hours (200: the targets' "
                         "least)")
    ap.add_argument("--held-out-confidence", nargs="*", type=float, default=[0.8, 0.9], metavar="P",
                    help="also the targets with the monitor's margin: thresholds calibrated below 1 a day, so that "
                         "--heldout-hours stay within it with probability P (0.8 0.9; none: leave them out)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    from worldmodel.results import add_flag, code, write_section

    add_flag(ap)
    args = ap.parse_args()
    if any(not 0 < p < 1 for p in args.held_out_confidence):
        ap.error("--held-out-confidence must be probabilities within (0, 1)")
    if any(not 0 < b < float("inf") for b in args.budgets):
        ap.error("--budgets must be positive numbers of alarm episodes per day")
    if args.calibration_runs == 1:
        ap.error("--calibration-runs must be 0 or at least 2")
    if args.checkpoint is not None and not args.checkpoint.is_file():
        ap.error(f"--checkpoint {args.checkpoint}: no such file (train one, or leave the flag out to train here)")
    started = time.perf_counter()
    out = args.out
    paths = simulate_all(args, out)

    ckpt = args.checkpoint or out / "model" / "checkpoint.pt"
    run_cfg = model_config(args)
    data = load([out / "normal"], run_cfg.data, run_cfg.train.seq)
    if args.checkpoint is None and not (args.reuse and ckpt.is_file()):
        for earlier in (ckpt, ckpt.parent / "metrics.jsonl"):  # train anew: the earlier run's log goes with it
            earlier.unlink(missing_ok=True)
        print(f"training {run_cfg.model.deter}-wide RSSM ({run_cfg.model.stoch}x{run_cfg.model.classes}) for "
              f"{run_cfg.train.steps} steps on {len(data.train)} normal runs")
        train(data, ckpt.parent, run_cfg)
    model, state = load_model(ckpt)
    data_cfg = DataConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in state["config"]["data"].items()})
    data = load([out / "normal"], data_cfg, state["config"]["train"]["seq"])
    describe, columns = state["data"], state["data"]["columns"]

    mcfg = MonitorConfig(smoothing=args.smoothing, alpha=args.alpha, warmup=args.warmup, combine=args.combine,
                         false_alarm_rate=args.false_alarm_rate, seed=args.seed, terms=tuple(args.terms),
                         shift_lambda=args.shift_lambda)
    val = data.val  # the calibration runs: normal, held out of training
    if paths["normal-calibration"]:  # and more normal runs that only calibrate
        extra = load([out / "normal-calibration"], dataclasses.replace(data_cfg, validation_fraction=0.5), 1)
        val = val + extra.train + extra.val
    bar = progress.bar(total=len(val), desc="calibrate")
    cal, kl_threshold, val_traces = calibrate_model(model, state, val, mcfg, progress=bar.update)
    bar.close()
    store_calibration(ckpt, state, cal, versions(*VERSIONS), {"kl_threshold": kl_threshold})
    fields = fields_of(columns)

    train_runs = [(e.obs, e.action) for e in data.train]
    pca, dpca = B.PCADetector(0, args.pca_variance).fit(train_runs), B.PCADetector(args.lags, args.pca_variance)
    dpca.fit(train_runs)
    arx = B.ARXDetector().fit(train_runs)
    wm_scale = B.residual_scale([corrected(t, cal.gain)[args.warmup:] for t in val_traces])

    wm_cusum = innovation.fit([innovations(t, cal) for t in val_traces], fields, args.cusum_k,
                              mcfg.shift_components, args.warmup, [t.pred for t in val_traces], args.cusum_clip)
    arx_cusum = innovation.fit([arx.innovations(e.obs, e.action) for e in val], fields, args.cusum_k,
                               mcfg.shift_components, args.warmup, [e.obs for e in val], args.cusum_clip)
    par = Par.fit([e.obs for e in val], fields, args.warmup)
    par_cusum = innovation.with_features(None, [par.residuals(e.obs) for e in val], par.field, 0, args.cusum_k,
                                         args.warmup, par.input_fields())
    print("parity relations: " + (", ".join(f"{fields[f][0]} from {', '.join(fields[g][0] for g in inputs)} "
                                            f"(residual {r:.3f} of its scale)"
                                            for f, inputs, r in zip(par.field, par.input_fields(), par.ratio))
                                  or "none"))
    ekf = ReactorEKF(read(paths["normal-test"][0]).metadata, columns)  # the campaign's physics, nominal
    val_ekf = ekf.run_innovations([(e.obs, e.action) for e in progress.bar(val, desc="ekf")])
    ekf_cusum = innovation.fit(val_ekf, fields, args.cusum_k, mcfg.shift_components, args.warmup,
                               [e.obs for e in val], args.cusum_clip)
    cusums = {"wm_cusum": (wm_cusum, [innovations(t, cal) for t in val_traces]),
              "arx_cusum": (arx_cusum, [arx.innovations(e.obs, e.action) for e in val]),
              "ekf_cusum": (ekf_cusum, val_ekf)}
    if len(par):  # the parity residuals' CUSUM alone in the per-sample table; wm_parity in the curve
        cusums["parity_cusum"] = (par_cusum, [par.residuals(e.obs) for e in val])
    for model_, nus in cusums.values():  # the per-sample table's h_j: each feature's own quantile
        feats = [innovation.feature_statistics(model_, nu, args.warmup) for nu in nus]
        model_.threshold = np.array([max(threshold([f[j] for f in feats], args.false_alarm_rate, args.warmup), 1e-9)
                                     for j in range(len(model_.center))])

    def statistics(obs, act, trace, ekf_nu) -> dict[str, np.ndarray]:
        """Every detector's statistic (T,) of one run; under "_features" the CUSUM detectors' per-feature
        statistics, which the curve calibrates at one quantile level."""
        nus = {"wm_cusum": innovations(trace, cal), "arx_cusum": arx.innovations(obs, act), "ekf_cusum": ekf_nu,
               **({"parity_cusum": par.residuals(obs)} if len(par) else {})}
        stats = {"wm_surprise": score_run(trace, cal, fields)["smoothed"],
                 "wm_residual": B.residual_statistic(corrected(trace, cal.gain), wm_scale),
                 "arx_residual": arx.statistics(obs, act)["residual"],
                 **{d: innovation.statistic(cusums[d][0], nu, args.warmup) for d, nu in nus.items()},
                 "_features": {d: innovation.feature_statistics(cusums[d][0], nu, args.warmup)
                               for d, nu in nus.items()}}
        stats.update({f"pca_{k}": v for k, v in pca.statistics(obs, act).items()})
        stats.update({f"dpca_{k}": v for k, v in dpca.statistics(obs, act).items()})
        return stats

    def stats_of(stats: dict, trace) -> dict[str, list[np.ndarray]]:
        surprise = wm_statistics(trace, cal, fields)
        feats = stats["_features"] if args.cusum_thresholds == "features" else \
            {d: [stats[d]] for d in stats["_features"]}
        return {"wm_surprise": surprise, "wm_combined": surprise + feats["wm_cusum"],
                "wm_parity": surprise + feats["wm_cusum"] + feats.get("parity_cusum", []),
                **{d: feats.get(d, [stats.get(d)]) for d in CURVE if d not in WM[:1] + WM[2:]}}

    val_stats = [statistics(e.obs, e.action, t, nu) for e, t, nu in zip(val, val_traces, val_ekf)]
    cal_stats = [] if args.no_curve else [stats_of(s, t) for s, t in zip(val_stats, val_traces)]
    del val_traces
    thresholds = {d: threshold([s[d] for s in val_stats], args.false_alarm_rate, args.warmup)
                  for d in val_stats[0] if not d.startswith("_")}
    thresholds["wm_surprise"] = cal.threshold  # the same quantile, as the monitor stores it
    results: dict[str, list[dict]] = {d: [] for d in thresholds}
    test = paths["normal-test"] + paths["faults"]
    ekf_nus = dict(zip(test, ekf.run_innovations([arrays(read(p), describe) for p in test])))
    twin_of = dict(zip(paths["faults"], paths["fault-free"]))
    sensors, bound, judged, day_bound = campaign_config(args).sensors, [], [], {}
    at = min(args.budgets, key=lambda b: abs(math.log(b)))  # the budget of the targets: 1 a day
    for path in progress.bar(test, desc="score"):
        rec = read(path)
        sc = detection.scenario_of(rec)
        obs, act = arrays(rec, describe)
        if path in twin_of:
            effect = fault_effect(obs, read(twin_of[path]), describe, sensors)
            bound.append(detection.detectability(effect, sc, args.warmup, args.false_alarm_rate))
            day_bound[path.name] = detection.detectability(effect, sc, args.warmup,
                                                           tradeoff.budget_rate(at, rec.sample_period_s))
        trace = trace_run(model, obs, act, mcfg)
        stats = statistics(obs, act, trace, ekf_nus[path])
        for d, stat in ((d, v) for d, v in stats.items() if not d.startswith("_")):
            results[d].append(detection.run_metrics(E.flagged(stat, thresholds[d], args.warmup), sc,
                                                    args.warmup))
        if not args.no_curve:
            judged.append(curve_run(path, rec, describe, stats_of(stats, trace)))
    tab = detection.table(results, args.false_alarm_rate, bound)
    tab["targets"] = detection.targets(tab, "wm_surprise")
    tab["thresholds"] = thresholds
    tab["setup"] = {"checkpoint": str(ckpt), "checkpoint_step": int(state.get("step", -1)),
                    "model": state["config"]["model"], "monitor": mcfg.to_dict(), "policy": args.policy,
                    "setpoints_K": [args.setpoint_low, args.setpoint_high],
                    "calibration_runs": len(val), "training_runs": len(data.train),
                    "test_normal_runs": len(paths["normal-test"]), "fault_runs": len(paths["faults"]),
                    "pca_components": pca.pca.components, "dpca_components": dpca.pca.components,
                    "dpca_lags": args.lags, "seed": args.seed, "versions": versions(*VERSIONS),
                    "seconds": round(time.perf_counter() - started, 1)}
    write_json(out / "fault_detection.json", tab)
    detection.write_png(out / "fault_detection.png", tab,
                        f"reactor fault detection at a {args.false_alarm_rate:.0%} false-alarm rate "
                        f"({len(paths['faults'])} fault runs, {len(paths['normal-test'])} normal runs)")
    lines = [detection.format_table(tab), "targets (wm_surprise):"]
    for name, t in tab["targets"].items():
        value = t.get("value", t.get("ratio"))
        shown = "-" if value is None else f"{value:.3f}"
        beside = f"  (bound {t['bound']:.3f})" if "bound" in t else ""
        lines.append(f"  {name:<28} {shown:>8}  target {t['target']}  {'met' if t['met'] else 'MISSED'}{beside}")
    print("\n".join(lines))
    curve = None if args.no_curve else trade_off(args, out, model, ekf, mcfg, describe, val, cal_stats, judged,
                                                 statistics, stats_of, day_bound)
    if curve:
        print("\n".join(curve["text"]))
    if args.results:
        setup = tab["setup"]
        body = (f"Seed {args.seed}: {setup['fault_runs']} fault runs and {setup['test_normal_runs']} normal test runs; "
                f"a {setup['model']['deter']}-wide RSSM ({setup['model']['stoch']} x {setup['model']['classes']}) "
                f"trained {setup['checkpoint_step']} steps on {setup['training_runs']} normal runs, thresholds "
                f"calibrated on {setup['calibration_runs']} normal runs to a {args.false_alarm_rate:.0%} "
                f"false-alarm rate.\n\n" + code("\n".join(lines)))
        name = f"fault-detection-seed-{args.seed}"
        print(f"wrote section {name} of {write_section(name, body, args.results)}")
        if curve:
            name = f"fault-detection-curve-seed-{args.seed}"
            body = (f"Seed {args.seed}, the same model and runs: {curve['text'][0][len('trade-off: '):]}. Per "
                    f"budget (false alarm episodes per day) and detector, the share of fault runs detected within "
                    f"the deadline, % / the median delay, min (- where more than half are missed); "
                    f"`examples/fault_detection.py` draws it as OUT/fault_curve.png.\n\n"
                    + curve["text"][2] + "\n\n" + code("\n".join(curve["text"][3:])))
            print(f"wrote section {name} of {write_section(name, body, args.results)}")
    print(f"wrote {out / 'fault_detection.json'}, {out / 'fault_detection.png'}"
          f"{'' if args.no_curve else ', ' + str(out / 'fault_curve.png') + ' (.csv, .json)'} in "
          f"{time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    try:
        main()
    except (RecordingError, DataError, TrainError, CheckpointError, OSError) as exc:
        sys.exit(f"fault_detection: error: {exc}")
