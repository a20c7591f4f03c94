"""Evaluation of world models: open-loop prediction on held-out runs against baselines, in one report.

On the held-out runs of the first checkpoint's split (its DataConfig and sequence length reproduce the split of the
same files), every model observes C steps of up to ``windows_per_run`` evenly spaced windows per run and imagines
H steps under the recorded actions; persistence and ARX (fitted on the training split only, see
:mod:`worldmodel.evaluation.baselines`) predict the same windows. Errors are normalised by the training split's standard
deviation (the model's ``obs_std`` buffer). Each window is scored, windows are averaged per run, and the spread
is taken across runs.

World models give a predictive distribution from K samples: every sample filters the context with its own
posterior samples and imagines with prior samples (``--seed`` fixes the draws). Their point prediction is the
predictive mean, the average of the K samples (with K = 1: the mode rollout, the most likely latent at every
step); the mode rollout is scored as well ("nmse_mode"). A decoder predicts the noise-free part of a reading, so
the samples scored (coverage, CRPS, sharpness) add Gaussian noise of the one-step errors on the context, with
their correlation across dimensions and each column's central 90 % spanning the 90 % quantile of its absolute
errors (``one_step_errors``; ``observation_noise`` off: the latent samples alone).
The anchored design's noise at horizon k is that one-step error grown by the model's own error growth from
horizon 1 to k, coordinate by coordinate (``AnchoredWorldModel.grow_errors``, from its training on its own
rollouts; a spectrum's along its principal components): its samples spread less than its forecast errs. ARX
samples add its Gaussian one-step residual noise; persistence has no distribution.

Every physical reading (one field of an observation channel: a temperature, a spectrum) is scored on its own
(:mod:`worldmodel.data.readings`: a vector field in the space of its leading principal components on the
training split), and the headline ``nmse`` is the mean over readings, each weighted alike.

``metrics.json`` (schema ``worldmodel-evaluation`` version 5: coverage from the truth's rank among the samples,
which a calibrated model brings to the level at any number of samples (``metrics.coverage``; version 4 took the
interval between sample quantiles: 79 % for a calibrated model's 90 % with 16 samples); version 4: world
models' ``filtering`` scores, the observation
noise scaled to the one-step errors' 90 % quantile instead of their second moment, and the anchored design's
grows with the horizon; version 3: ``nmse`` is the mean over readings, the mean over
dimensions that version 2 called ``nmse`` is ``nmse_dims``, and ``readings`` are new; version 2: coverage, CRPS
and sharpness of world models include the observation noise, which version 1 left out; H lists are indexed by
horizon h - 1, "spread"
objects hold ``mean``, ``std`` (across runs, ddof 1), ``q05``, ``q25``, ``median``, ``q75``, ``q95``, each a list
over horizons 1..H)::

    schema, schema_version
    config:   context, horizon, samples, seed, windows_per_run, lab_threshold, min_runs, observation_noise,
              arx {p, q, ridge, auto}, device
    data:     paths, files, plant, obs_topics, action_topics, dimensions (label per observation dimension),
              channels {topic: [first, end) dimension range}, readings {name "topic.field": {columns [first,
              end), components (1 for a scalar), explained}}, train_runs, heldout_runs (names),
              runs_evaluated, windows [{run, start}], training_split_matches_checkpoint
    checkpoints: [{name, path, step, model {design, kind, stochastic, deter, stoch, classes}, train_steps}]
    versions: worldmodel, plants, torch, numpy, matplotlib, python
    models:   {name: {
        kind:         "world_model" | "persistence" | "arx"
        world models: point ("mean of samples" | "mode rollout"), nmse_mode (spread of the mode rollout's),
                      filtering {reconstruction, forecast (null for the dreamer design), arx_one_step: {reading:
                      normalised MSE over the steps after the context, every step observed}} (``filtering_scores``)
        nmse:         spread of the point prediction's normalised MSE, the mean over readings (each alike),
                      plus per_run (R x H)
        nmse_dims:    the same, the mean over observation dimensions
        lab_horizon:  first h where nmse.mean exceeds lab_threshold, null if none within H
        readings:     {name: {nmse: spread, lab_horizon, nmse_columns: list over H, the mean over the field's
                      columns (a vector field's per-wavelength figure)}}
        channels:     {topic: {nmse: spread, lab_horizon}}
        dimensions:   {nmse_mean: H x O, the mean across runs per observation dimension}
        samples:      null, or (K >= 2) {nmse_of_mean: spread (error of the K samples' mean, over readings),
                      coverage_50, coverage_90: spread of the share of truths inside the central 50 % / 90 %
                      sample interval, crps: spread of the CRPS in normalised units (fair estimator),
                      sharpness: spread of the samples' standard deviation (normalised),
                      latent_sharpness: the same of a world model's samples before the observation noise
                      (0: a deterministic model), observation_noise: null or the noise added, O (normalised),
                      overall {coverage_50, coverage_90, crps}: means over horizons and runs,
                      channels {topic: {crps: list over H, coverage_90: list over H}},
                      readings {name: {coverage_50, coverage_90: lists over H, the mean across runs}}}
        arx only:     p, q, ridge, rows, spectral_radius, lag_scores (lag -> score, with auto lags)}}

Non-finite numbers (a diverging baseline) are written as null.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from plants.files import write_json
from plants.provenance import versions
from plants.recording import Columns
from worldmodel.errors import DataError
from worldmodel.progress import bar as progress_bar  # 'bar' and 'progress' are local names here
from worldmodel import checkpoint
from worldmodel.data import readings
from worldmodel.data.loader import Dataset, load

from . import metrics
from .baselines import ARX, persistence, select_lags
from .openloop import rollout, window_arrays, windows
from .scoring import json_numbers, json_spread, score

SCHEMA, SCHEMA_VERSION = "worldmodel-evaluation", 5
_MAX_SAMPLE_BYTES = 2 << 30
"""Largest sample array (K x N x H x O float32) the evaluator holds per model."""


@dataclass(frozen=True)
class EvalConfig:
    context: int | None = None
    """Observed steps C before imagining; None: the first checkpoint's training context."""
    horizon: int = 50
    """Imagined steps H; every horizon 1..H is scored."""
    samples: int = 16
    """Samples K of each world model's predictive distribution (and of ARX's); 1: point predictions only."""
    windows_per_run: int = 4
    seed: int = 0
    """Seed of the sampling (torch for the models, numpy for ARX's noise)."""
    arx_p: int | None = 2
    """ARX output lags p; None: chosen by validation on the training runs (then q = p)."""
    arx_q: int | None = None
    """ARX input lags q; None: q = p."""
    ridge: float = 1e-4
    """ARX ridge penalty per training row (standardised regressors)."""
    min_runs: int = 2
    """Fewest held-out runs long enough for C + H steps that make a spread across runs."""
    lab_threshold: float = metrics.LAB_THRESHOLD
    device: str = "cpu"
    chunk: int = 1024
    """Sequences per forward pass of a world model."""
    observation_noise: bool = True
    """Add the one-step errors to a world model's samples as Gaussian noise (``one_step_errors``): its
    samples then predict readings, instrument noise included, as coverage and CRPS need; the point prediction
    (their mean before the noise) is unchanged."""


NOISE_STEPS = 3
"""One-step errors for the observation noise come from the last this many context steps of every window."""
NORMAL_Q90 = 1.6448536269514722
"""The 95 % quantile of the standard normal: a Gaussian's central 90 % spans +- this many standard deviations."""


@dataclass
class Loaded:
    name: str
    path: str
    model: torch.nn.Module
    state: dict


def _load_checkpoint(name: str, path: Path, device: str) -> Loaded:
    from worldmodel.checkpoint import load_model

    model, state = load_model(path, device)  # its run configuration is read there (checkpoint.run_config)
    try:
        state["data"]["columns"]
    except (KeyError, TypeError):
        raise checkpoint.unreadable(path) from None
    return Loaded(name, str(path), model, state)


def describe_difference(trained: dict, data: dict) -> str:
    """What differs between a checkpoint's data description and the data's, in words ('' if nothing)."""
    for key, what in (("obs_topics", "observation channels"), ("action_topics", "action channels")):
        if list(trained[key]) != list(data[key]):
            return (f"the data's {what} are {', '.join(data[key]) or 'none'}, the checkpoint's "
                    f"{', '.join(trained[key]) or 'none'}")
    cols_t, cols_d = Columns.of(trained["columns"]), Columns.of(data["columns"])
    for ct, cd in zip(cols_t, cols_d):
        if ct != cd:
            return (f"observation field {cd.topic}.{cd.field} has size {cd.size} in the data, the checkpoint has "
                    f"{ct.topic}.{ct.field} of size {ct.size}")
    if len(cols_t) != len(cols_d):
        return f"the data has {len(cols_d)} observation fields, the checkpoint {len(cols_t)}"
    for key, value in trained["spec"].items():
        if data["spec"].get(key) != value:
            return f"{key} is {data['spec'].get(key)} in the data, {value} in the checkpoint"
    return ""


def _plant(data: Dataset) -> str:
    from plants.recording import RecordingError, read

    try:
        return str(read(data.train[0].name, topics=[]).metadata.get("plant", "unknown"))
    except RecordingError:
        return "unknown"


def _check_comparable(main: Loaded, other: Loaded) -> None:
    diff = describe_difference(main.state["data"], other.state["data"])
    if diff:
        raise DataError(f"{other.path} cannot be compared with {main.path}: they were trained on different data "
                        f"({diff.replace('the data', 'the first').replace('the checkpoint', 'this one')})")
    if not _same_normalisation(other.model, main.model.obs_mean.cpu().numpy(), main.model.obs_std.cpu().numpy()):
        raise DataError(f"{other.path} was trained on other runs than {main.path} (its training split's "
                        f"normalisation differs); models compared in one report need the same split")


def _same_normalisation(model, obs_mean: np.ndarray, obs_std: np.ndarray) -> bool:
    """Whether the model's stored training-split statistics are these (then it was trained on the same runs)."""
    for buf, ours in (("obs_mean", obs_mean), ("obs_std", obs_std)):
        theirs = getattr(model, buf).cpu().numpy()
        if theirs.shape != ours.shape or not np.allclose(theirs, ours, rtol=1e-5,
                                                         atol=1e-6 * (np.abs(theirs).max() + 1e-12)):
            return False
    return True


def one_step_errors(model, obs: np.ndarray, act: np.ndarray, context: int, cfg: EvalConfig) -> np.ndarray:
    """(M, O) physical units: the errors of the model's one-step (mode) prediction of each of the last
    ``NOISE_STEPS`` context steps of every window (M = windows x steps), from the context steps before it. What a
    world model's samples leave out: the instruments' noise (a decoder predicts the noise-free part) and the
    one-step model error. Only context steps are used, never a step that is scored."""
    errors = []
    for c in range(max(1, context - NOISE_STEPS), context):
        pred = rollout(model, obs, act, c, 1, samples=1, mode=True, device=cfg.device, chunk=cfg.chunk)[0, :, 0]
        errors.append(pred.astype(np.float64) - obs[:, c])
    return np.concatenate(errors)


def observation_noise(errors: np.ndarray, std: np.ndarray, basis: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """Gaussian draws (..., O) physical shaped like the one-step errors (M, O) physical, from standard normal eps
    (..., O): the errors' second moment across dimensions (a spectrum's error, correlated over wavelengths, keeps
    its shape; independent noise per column would be far too narrow on its components), then each coordinate of
    ``basis`` ((O, O) orthonormal, in columns normalised by std (O,)) scaled so that its central 90 % spans the
    90 % quantile of its absolute errors. A runaway's few large errors would otherwise widen every window's
    interval: the second moment is theirs. In a spectrum they lie along its leading component, so the scale is set
    per component (the anchored design's ``error_basis``), not per column, where the white noise hides them."""
    c = (errors / std) @ basis
    w, v = np.linalg.eigh(c.T @ c / len(c))
    factor = v * np.sqrt(np.clip(w, 0, None))  # factor @ factor.T = C^T C / M
    rms, q90 = np.sqrt(np.mean(np.square(c), 0)), np.quantile(np.abs(c), 0.9, axis=0) / NORMAL_Q90
    scale = np.where(rms > 0, q90 / np.where(rms > 0, rms, 1.0), 0.0)
    return eps @ ((scale[:, None] * factor).T @ basis.T * std).astype(np.float32)


def model_predictions(model, obs, act, cfg: EvalConfig, context: int):
    """(point (N, H, O), samples (K, N, H, O) or None, mode rollout (N, H, O), latent samples or None, the
    observation noise (O,) or None).

    The point prediction is the predictive mean, the average of the K samples drawn under ``cfg.seed`` (what
    minimises the expected squared error); with K = 1 it is the mode rollout (the most likely latent at every
    step, which is also what training's validation scores). With ``cfg.observation_noise`` the samples returned
    carry Gaussian noise with the correlation of ``one_step_errors`` across dimensions, each coordinate (the
    model's ``error_basis``, else each column) scaled so that its central 90 % spans the 90 % quantile of its
    absolute errors (drawn from (seed, 2); the anchored design's grows with the horizon by ``grow_errors``);
    the latent samples are the model's own.
    """
    H = cfg.horizon
    mode = rollout(model, obs, act, context, H, samples=1, mode=True, device=cfg.device, chunk=cfg.chunk)[0]
    if cfg.samples < 2:
        return mode, None, mode, None, None
    with torch.random.fork_rng(devices=[cfg.device] if cfg.device.startswith("cuda") else []):
        torch.manual_seed(cfg.seed)
        latent = rollout(model, obs, act, context, H, samples=cfg.samples, mode=False, device=cfg.device,
                         per_sample_posterior=True, chunk=cfg.chunk)
    if not cfg.observation_noise or context < 2:
        return latent.mean(0), latent, mode, None, None
    errors = one_step_errors(model, obs, act, context, cfg)  # (M, O)
    basis = model.error_basis() if hasattr(model, "error_basis") else np.eye(errors.shape[1])
    eps = np.random.default_rng([cfg.seed, 2]).standard_normal(latent.shape, dtype=np.float32)
    added = observation_noise(errors, model.obs_std.cpu().numpy().astype(np.float64), basis, eps)
    noise = np.quantile(np.abs(errors), 0.9, axis=0) / NORMAL_Q90
    if hasattr(model, "grow_errors"):  # the anchored design: its error grows with the horizon beyond its spread
        added = model.grow_errors(added)
    return latent.mean(0), latent + added, mode, latent, noise


@torch.no_grad()
def filtering_scores(model, obs: np.ndarray, act: np.ndarray, context: int, arx: ARX, std: np.ndarray, runs,
                     fitted) -> dict:
    """How well the model holds the present: with every step of the windows observed (obs (N, T, O), act (N, T,
    A) physical), each reading's normalised MSE over the steps after the context of its posterior reconstruction
    (o_t in hand), of its one-step forecast while filtering (the anchored design's y^_t, before o_t; None for
    the dreamer design, which has none), and of ARX's one-step forecast (measured regressors), each the mean over
    runs. Returns {"reconstruction", "forecast", "arx_one_step": {reading: value}}."""
    device = model.obs_mean.device
    o = torch.as_tensor(obs, device=device)
    a = torch.as_tensor(act, device=device)
    first = torch.zeros(o.shape[:2], dtype=torch.bool, device=device)
    first[:, 0] = True
    out = model.observe(o, a, first, mode=True)
    later = slice(context, None)
    truth = obs[:, later]

    def score(pred):
        err = readings.squared_error(pred[:, later], truth, fitted, std).mean(1)  # (N, R)
        by_run = metrics.per_run(err, runs).mean(0)
        return {r.name: float(v) for r, v in zip(fitted, by_run)}

    forecast = out.get("forecast")
    return {"reconstruction": score(out["pred"].float().cpu().numpy()),
            "forecast": None if forecast is None else score(forecast.float().cpu().numpy()),
            "arx_one_step": score(arx.one_step(obs, act))}


def evaluate(checkpoints: list[tuple[str | None, Path]], data_paths: list, cfg: EvalConfig, progress: bool = True,
             cache: bool = True, warn=lambda s: print(f"worldmodel evaluate: warning: {s}", file=sys.stderr)):
    """Evaluate the checkpoints (name or None, path; the first defines the split) on ``data_paths``.

    Returns (report: the metrics.json dict, arrays: what the plots need {"context_obs" (N, C, O), "truth"
    (N, H, O), "runs" (N,), "points" {name: (N, H, O)}, "samples" {name: (K, N, H, O)}, "latent" {world model:
    its samples before the observation noise (K, N, H, O)}, "readings" [Reading]}).
    """
    from plants.recording import find

    names = _names(checkpoints)
    main = _load_checkpoint(names[0], checkpoints[0][1], cfg.device)
    run_cfg = checkpoint.run_config(main.state, main.path)
    data = load(data_paths, run_cfg.data, run_cfg.train.seq, cache=cache)
    diff = describe_difference(main.state["data"], data.describe())
    if diff:
        raise DataError(f"{main.path} was trained on other data than {', '.join(map(str, data_paths))}: {diff} "
                        f"(data plant {_plant(data)}: a checkpoint and data from different plants?)")
    for w in data.warnings:
        warn(w)
    same_split = _same_normalisation(main.model, data.obs_mean, data.obs_std)
    if not same_split:
        warn(f"the data's training split differs from {main.path}'s (other normalisation statistics): these are "
             "not the files it was trained on, and its held-out runs are not known to be unseen")
    others = [_load_checkpoint(n, p, cfg.device) for n, (_, p) in zip(names[1:], checkpoints[1:])]
    for other in others:
        _check_comparable(main, other)
    context = cfg.context or run_cfg.train.context
    length = context + cfg.horizon
    longest = max(len(ep) for ep in data.val)
    if length > longest:
        raise DataError(f"context {context} + horizon {cfg.horizon} = {length} steps is longer than every "
                        f"held-out run (the longest has {longest} steps); lower --horizon or --context")
    wins = windows(data.val, length, cfg.windows_per_run)
    runs = np.array([i for i, _ in wins])
    n_runs = len(np.unique(runs))
    if n_runs < cfg.min_runs:
        raise DataError(f"only {n_runs} held-out run(s) of {len(data.val)} ({len(data.train)} runs trained on) "
                        f"have {length} steps; a spread across runs needs at least {cfg.min_runs} (--min-runs): "
                        "evaluate on more runs, or train with a larger --validation-fraction")
    obs, act = window_arrays(data.val, wins, length)
    truth = obs[:, context:]
    need = cfg.samples * obs.shape[0] * cfg.horizon * obs.shape[2] * 4
    if cfg.samples > 1 and need > _MAX_SAMPLE_BYTES:
        raise DataError(f"{cfg.samples} samples of {len(wins)} windows x {cfg.horizon} steps x {obs.shape[2]} "
                        f"dimensions need {need / 2**30:.1f} GiB per model; lower --samples or --windows-per-run")
    std = main.model.obs_std.cpu().numpy().astype(np.float64)
    columns = Columns.of(main.state["data"]["columns"])
    labels, channels = columns.labels(), {t: [s.start, s.stop] for t, s in columns.groups.items()}
    fitted = readings.fit(columns, [ep.obs for ep in data.train], main.model.obs_mean.cpu().numpy(), std)
    bar = progress_bar(total=2 + len(names), desc="evaluate", unit="model", quiet=not progress)
    points, samples, latents, entries = {}, {}, {}, {}
    points["persistence"] = persistence(obs, context, cfg.horizon)
    entries["persistence"] = {"kind": "persistence", **score(points["persistence"], None, truth, std, runs,
                                                             channels, cfg.lab_threshold, fitted)}
    bar.update(1)
    arx, lag_scores = fit_arx(data, cfg, context)
    arx_name = f"arx({arx.p},{arx.q})"
    points[arx_name] = arx.predict(obs, act, context, cfg.horizon)
    if cfg.samples >= 2:
        samples[arx_name] = arx.predict(obs, act, context, cfg.horizon, cfg.samples,
                                        np.random.default_rng([cfg.seed, 1]))
    entries[arx_name] = {"kind": "arx", **score(points[arx_name], samples.get(arx_name), truth, std, runs, channels,
                                                cfg.lab_threshold, fitted),
                         "p": arx.p, "q": arx.q, "ridge": arx.ridge, "rows": arx.rows,
                         "spectral_radius": json_numbers(arx.spectral_radius()),
                         "lag_scores": {str(k): json_numbers(v) for k, v in lag_scores.items()} if lag_scores else None}
    bar.update(1)
    for ck in [main, *others]:
        point, smp, mode, latent, noise = model_predictions(ck.model, obs, act, cfg, context)
        points[ck.name] = point
        if smp is not None:
            samples[ck.name] = smp
            latents[ck.name] = smp if latent is None else latent
        mode_by_run = metrics.per_run(metrics.squared_error(mode, truth, std), runs).mean(-1)
        entries[ck.name] = {"kind": "world_model", **score(point, smp, truth, std, runs, channels,
                                                           cfg.lab_threshold, fitted, latent, noise),
                            "point": "mean of samples" if smp is not None else "mode rollout",
                            "nmse_mode": json_spread(mode_by_run),
                            "filtering": filtering_scores(ck.model, obs, act, context, arx, std, runs, fitted)}
        bar.update(1)
    bar.close()
    report = {
        "schema": SCHEMA, "schema_version": SCHEMA_VERSION,
        "config": {"context": context, "horizon": cfg.horizon, "samples": cfg.samples, "seed": cfg.seed,
                   "windows_per_run": cfg.windows_per_run, "lab_threshold": cfg.lab_threshold,
                   "min_runs": cfg.min_runs, "observation_noise": cfg.observation_noise,
                   "arx": {"p": arx.p, "q": arx.q, "ridge": cfg.ridge, "auto": cfg.arx_p is None},
                   "device": cfg.device},
        "data": {"paths": [str(p) for p in data_paths], "files": len(find(data_paths)),
                 "plant": _plant(data), "obs_topics": list(data.obs_topics), "action_topics": list(data.action_topics),
                 "dimensions": labels, "channels": channels,
                 "readings": {r.name: r.describe() for r in fitted}, "train_runs": len(data.train),
                 "heldout_runs": [ep.name for ep in data.val], "runs_evaluated": n_runs,
                 "windows": [{"run": data.val[i].name, "start": s} for i, s in wins],
                 "training_split_matches_checkpoint": same_split},
        "checkpoints": [_checkpoint_entry(ck) for ck in [main, *others]],
        "versions": versions("worldmodel", "plants", "torch", "numpy", "matplotlib", "python"),
        "models": entries,
    }
    arrays = {"context_obs": obs[:, :context], "truth": truth, "runs": runs, "points": points, "samples": samples,
              "main": main.name, "arx": arx_name, "readings": fitted, "latent": latents}
    return report, arrays


def _names(checkpoints) -> list[str]:
    """Given names, else the run folder's name; made unique and distinct from the baselines'."""
    out = []
    for name, path in checkpoints:
        base = name or (path.parent.name if path.name == "checkpoint.pt" and path.parent.name else path.stem)
        candidate, k = base, 2
        while candidate in out or candidate == "persistence" or candidate.startswith("arx("):
            candidate, k = f"{base}-{k}", k + 1
        out.append(candidate)
    return out


def fit_arx(data: Dataset, cfg: EvalConfig, context: int) -> tuple[ARX, dict]:
    stats = dict(obs_mean=data.obs_mean, obs_std=data.obs_std, act_mean=data.act_mean, act_std=data.act_std)
    lag_scores = {}
    p, q = cfg.arx_p, cfg.arx_q
    if p is None:
        p, lag_scores = select_lags(data.train, context, cfg.horizon, ridge=cfg.ridge,
                                    per_run=cfg.windows_per_run, **stats)
    q = p if q is None else q
    if max(p, q) > context:
        raise DataError(f"ARX lags ({p}, {q}) need a context of at least {max(p, q)} steps, got {context}")
    return ARX.fit(data.train, p, q, cfg.ridge, **stats), lag_scores


def _checkpoint_entry(ck: Loaded) -> dict:
    m = ck.state["config"]["model"]
    return {"name": ck.name, "path": ck.path, "step": int(ck.state.get("step", -1)),
            "model": {k: m.get(k, "dreamer" if k == "design" else None)
                      for k in ("design", "kind", "stochastic", "deter", "stoch", "classes")},
            "train_steps": ck.state["config"]["train"].get("steps")}


def write_report(path: Path, report: dict) -> None:
    """metrics.json: strict JSON (no NaN), lists of numbers on one line each (a matrix: one row per line), the rest
    indented; written atomically."""
    write_json(path, report, allow_nan=False, compact_lists=True, newline=True)
