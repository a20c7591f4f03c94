"""The loop: imagine every candidate experiment, measure the model's uncertainty, run the plant only above the
threshold (calibrated first when not given), and score what was accepted (see :mod:`worldmodel.workbench`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from plants.reactor import simulate
from plants.recording import read
from worldmodel.errors import CheckpointError, DataError

from .plant import Candidate, Start, candidate_campaign, readings, recorded_truth, simulate_candidates

OPEN_LOOP = ("prbs", "sine", "constant")
"""The reactor policies whose actions are known before the run (PI control closes the loop on the readings)."""
FAMILIES = OPEN_LOOP + ("open-loop",)
"""Candidate families: one open-loop policy, or 'open-loop' (prbs, sine, constant in turn)."""
CANDIDATE_BASE = 1
"""Campaign index of the first candidate (the simulated start is index 0)."""
CALIBRATION_BASE = 100_000
"""Campaign index of the first calibration candidate: its runs do not depend on the number of candidates."""


@dataclass(frozen=True)
class WorkbenchConfig:
    """One exploration: how many candidates, how they are judged, and the seed of everything random."""

    candidates: int = 16
    """Candidate experiments N (always-real would run all of them)."""
    threshold: float | None = None
    """Uncertainty above which a candidate is run for real (normalised variance); None: calibrate it."""
    samples: int = 16
    """Imagined trajectories K per candidate and checkpoint (at least 2: u is their spread)."""
    horizon: int = 50
    """Length of every experiment H, samples (the real run records H + 1: the start and H steps)."""
    context: int = 16
    """Real readings C the model observes before imagining (the start's first C samples)."""
    policy: str = "prbs"
    """Candidate family: prbs (coolant steps), sine (sweep), constant (one step), open-loop (the three in turn)."""
    seed: int = 0
    """Campaign seed of the start, candidates and calibration runs, and of the model's samples."""
    calibration: int = 8
    """Calibration cases when threshold is None: simulated candidates (real runs, counted in the cost), or
    windows of held-out recordings (see ``recorded_calibration``)."""
    tolerance: float = 0.1
    """Normalised MSE that counts as an acceptable prediction (for calibration and the report)."""
    risk: float = 0.1
    """Largest share of the accepted calibration cases allowed above the tolerance."""

    def __post_init__(self) -> None:
        if self.candidates < 1 or self.horizon < 1 or self.context < 1 or self.calibration < 1:
            raise ValueError("candidates, horizon, context and calibration must be >= 1")
        if self.samples < 2:
            raise ValueError(f"samples must be >= 2 (the uncertainty is their spread), got {self.samples}")
        if self.threshold is not None and not self.threshold >= 0:
            raise ValueError(f"threshold must be >= 0 (or None to calibrate it), got {self.threshold}")
        if self.policy not in FAMILIES:
            raise ValueError(f"unknown candidate family {self.policy!r}; choose from {', '.join(FAMILIES)}")
        if not (self.tolerance > 0 and math.isfinite(self.tolerance)) or not 0 <= self.risk <= 1:
            raise ValueError("tolerance must be positive and finite, risk within 0-1")


def load_ensemble(paths, device: str):
    """(models, first checkpoint's state) for one or more checkpoints trained on the same channels, with one
    action (the coolant input the candidates plan)."""
    from worldmodel.checkpoint import load_model

    models, states = zip(*(load_model(p, device) for p in paths))
    for p, s in zip(paths[1:], states[1:]):
        if s["data"] != states[0]["data"]:
            raise CheckpointError(f"{p}: trained on other channels than {paths[0]}; an ensemble needs the same data")
    data = states[0]["data"]
    if data["spec"]["action_size"] != 1:
        raise DataError(f"{paths[0]}: explore plans one coolant input; this model takes "
                        f"{data['spec']['action_size']} actions")
    return list(models), states[0]


def plan_candidates(start: Start, cfg: WorkbenchConfig, indices) -> list[Candidate]:
    """Candidates for campaign indices; the j-th of them uses kind family[j mod 3] under 'open-loop'."""
    out = []
    for j, index in enumerate(indices):
        kind = OPEN_LOOP[j % len(OPEN_LOOP)] if cfg.policy == "open-loop" else cfg.policy
        camp = candidate_campaign(start, kind, cfg.horizon)
        u = simulate.plan(camp, cfg.seed, int(index)).u_open[:cfg.horizon]
        out.append(Candidate(int(index), kind, camp, u.reshape(-1, 1).astype(np.float32)))
    return out


def _torch_seed(*key: int) -> int:
    return int(np.random.SeedSequence(list(key)).generate_state(1, np.uint64)[0] >> 1)


@torch.no_grad()
def imagine(models, start: Start, action: np.ndarray, samples: int, key: tuple[int, ...]) -> np.ndarray:
    """Imagined readings (M * K, H, O) float32, physical units, of M models x K samples under action (H, A).

    Each sample filters the context with its own posterior sample, then rolls the prior. The samples of
    candidate ``key`` come from the seed (key, member) alone: the same whatever else is imagined.
    """
    preds = []
    for m, model in enumerate(models):
        dev = model.obs_std.device
        obs = torch.as_tensor(start.obs, device=dev).expand(samples, -1, -1).contiguous()  # (K, C, O)
        act = torch.as_tensor(start.action, device=dev).expand(samples, -1, -1).contiguous()
        first = torch.zeros(obs.shape[:2], dtype=torch.bool, device=dev)
        first[:, 0] = True
        plan = torch.as_tensor(action, device=dev).expand(samples, -1, -1).contiguous()  # (K, H, A)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(_torch_seed(*key, m))
            # the state after t = C-1 saw a_{C-2}; imagining the experiment's steps 1 .. H uses a'_0 .. a'_{H-1}
            state = model.observe(obs, act, first)["state"]
            preds.append(model.imagine(state, plan, samples=1)["obs"][0].float().cpu().numpy())
    return np.concatenate(preds)


def _imagine_all(models, start: Start, cands: list[Candidate], cfg: WorkbenchConfig, step=None) -> list:
    preds = []
    for c in cands:
        preds.append(imagine(models, start, c.action, cfg.samples, (cfg.seed, c.index)))
        if step:
            step(1)
    return preds


def uncertainty(pred: np.ndarray, obs_std: np.ndarray) -> float:
    """Mean over steps and dimensions of the variance across samples (axis 0) of pred (S, H, O) / obs_std (O,)."""
    return float((pred.astype(np.float64) / obs_std).var(0, ddof=1).mean())


def nmse(mean: np.ndarray, truth: np.ndarray, obs_std: np.ndarray) -> float:
    """Normalised MSE of a prediction (H, O) against the truth (H, O): mean of ((mean - truth) / obs_std)^2."""
    return float((((mean.astype(np.float64) - truth) / obs_std) ** 2).mean())


def calibrate_uncertainty(u: np.ndarray, err: np.ndarray, tolerance: float, risk: float) -> float:
    """The largest calibration uncertainty t such that of the candidates with u <= t at most a share ``risk`` has
    err > tolerance; 0.0 (run everything) when no such t exists."""
    order = np.argsort(u, kind="stable")
    us, bad = u[order], np.cumsum(err[order] > tolerance)
    cuts = [i for i in range(len(us)) if i == len(us) - 1 or us[i + 1] > us[i]]  # whole groups of equal u
    ok = [i for i in cuts if bad[i] <= risk * (i + 1)]
    return float(us[max(ok)]) if ok else 0.0


def tradeoff(u: np.ndarray, err: np.ndarray, tolerance: float) -> list[dict]:
    """Real runs and accepted error at every threshold where a decision changes: 0 and each distinct u."""
    points = []
    for t in np.concatenate([[0.0], np.unique(u)]):
        accepted = u <= t
        points.append({"threshold": float(t), "real_runs": int((~accepted).sum()),
                       "saved_runs": int(accepted.sum()),
                       "accepted_nmse_mean": float(err[accepted].mean()) if accepted.any() else None,
                       "accepted_nmse_max": float(err[accepted].max()) if accepted.any() else None,
                       "accepted_over_tolerance": int((err[accepted] > tolerance).sum())})
    return points


def recorded_calibration(models, paths, columns, action_topics, cfg: WorkbenchConfig, obs_std) -> dict:
    """Calibration from recordings that exist already (held-out runs: not counted as real runs): windows of C
    context steps and H steps under the recorded actions, ceil(calibration / runs) evenly spaced per run."""
    from plants.recording import find

    files = find(paths)
    per_run, rows = -(-cfg.calibration // len(files)), []
    for f in files:
        obs, action = readings(read(f), columns, action_topics)
        c, last = cfg.context, len(obs) - cfg.context - cfg.horizon
        if last < 0:
            continue
        for s in np.unique(np.linspace(0, last, per_run).round().astype(int)):
            start = Start(str(f), None, obs[s:s + c], action[s:s + c], {})
            # the recorded a_{s+C-1} .. plays the candidate's a'_0 ..; the truth is o_{s+C} .. o_{s+C+H-1}
            pred = imagine(models, start, action[s + c - 1:s + c - 1 + cfg.horizon], cfg.samples,
                           (cfg.seed, CALIBRATION_BASE, len(rows)))
            rows.append((f"{f}@{s}", uncertainty(pred, obs_std),
                         nmse(pred.mean(0), obs[s + c:s + c + cfg.horizon], obs_std)))
    if not rows:
        raise DataError(f"no calibration recording has {cfg.context + cfg.horizon} samples for --context "
                        f"{cfg.context} + --horizon {cfg.horizon}")
    return {"source": "recordings", "runs": 0, "windows": [r[0] for r in rows],
            "uncertainty": [r[1] for r in rows], "nmse": [r[2] for r in rows]}


def simulated_calibration(models, start: Start, columns, action_topics, cfg: WorkbenchConfig, obs_std, out_dir,
                          step=None) -> dict:
    """Calibration on ``cfg.calibration`` fresh candidates of the same family, simulated for real (counted)."""
    calib = plan_candidates(start, cfg, range(CALIBRATION_BASE, CALIBRATION_BASE + cfg.calibration))
    preds = _imagine_all(models, start, calib, cfg, step)
    paths = simulate_candidates(calib, out_dir, cfg.seed, len(calib), step)
    err = [nmse(p.mean(0), recorded_truth(c, paths[c.index], columns, action_topics, cfg.horizon), obs_std)
           for c, p in zip(calib, preds)]
    return {"source": "simulated", "runs": len(calib), "indices": [c.index for c in calib],
            "policies": [c.kind for c in calib], "uncertainty": [uncertainty(p, obs_std) for p in preds],
            "nmse": err, "files": [str(paths[c.index]) for c in calib]}


def explore(models, columns, action_topics, start: Start, cfg: WorkbenchConfig, out, bar=None,
            calibration_data=None) -> tuple[dict, dict]:
    """The loop. Writes out/real, out/scoring and out/calibration; returns (report, arrays).

    calibration_data: recordings (files or folders) to calibrate on instead of simulated candidates (when
    ``cfg.threshold`` is None). arrays: "imagined_mean", "imagined_std", "truth", "outcome" (the real readings
    where a candidate ran, else the imagined mean) (N, H, O) float32; "action" (N, H, A); "uncertainty", "nmse"
    (N,); "real" (N,) bool. bar: optional tqdm-like object (total and update) for progress.
    """
    out = Path(out)
    obs_std = models[0].obs_std.cpu().numpy().astype(np.float64)
    step = bar.update if bar is not None else None
    cands = plan_candidates(start, cfg, range(CANDIDATE_BASE, CANDIDATE_BASE + cfg.candidates))
    if bar is not None:
        bar.total = 3 * len(cands) + (2 * cfg.calibration if cfg.threshold is None and not calibration_data else 0)
        bar.refresh()
    preds = _imagine_all(models, start, cands, cfg, step)
    u = np.array([uncertainty(p, obs_std) for p in preds])
    calibration, threshold = None, cfg.threshold
    if threshold is None:
        if calibration_data:
            calibration = recorded_calibration(models, calibration_data, columns, action_topics, cfg, obs_std)
        else:
            calibration = simulated_calibration(models, start, columns, action_topics, cfg, obs_std,
                                                out / "calibration", step)
        threshold = calibrate_uncertainty(np.array(calibration["uncertainty"]), np.array(calibration["nmse"]),
                                          cfg.tolerance, cfg.risk)
    real = u > threshold
    real_paths = simulate_candidates([c for c, r in zip(cands, real) if r], out / "real", cfg.seed, len(cands), step)
    # the accepted candidates' truth, for scoring only: these runs are not part of the loop's cost
    score_paths = simulate_candidates([c for c, r in zip(cands, real) if not r], out / "scoring", cfg.seed,
                                      len(cands), step)
    files = {**real_paths, **score_paths}
    truth = np.stack([recorded_truth(c, files[c.index], columns, action_topics, cfg.horizon) for c in cands])
    mean = np.stack([p.mean(0) for p in preds]).astype(np.float32)
    err = np.array([nmse(m, t, obs_std) for m, t in zip(mean, truth)])
    report = summary(u, err, real, threshold, cfg, calibration)
    report["candidates"] = [{"index": c.index, "policy": c.kind, "uncertainty": float(ui), "real": bool(r),
                             "nmse": float(e), "file": str(files[c.index])}
                            for c, ui, r, e in zip(cands, u, real, err)]
    report["tradeoff"] = tradeoff(u, err, cfg.tolerance)
    arrays = {"imagined_mean": mean, "imagined_std": np.stack([p.std(0, ddof=1) for p in preds]).astype(np.float32),
              "truth": truth, "outcome": np.where(real[:, None, None], truth, mean).astype(np.float32),
              "action": np.stack([c.action for c in cands]), "uncertainty": u, "nmse": err, "real": real}
    return report, arrays


def summary(u: np.ndarray, err: np.ndarray, real: np.ndarray, threshold: float, cfg: WorkbenchConfig,
            calibration: dict | None) -> dict:
    """The figures: real runs against always-real, and the error of what was accepted without a run."""
    n, n_real = len(u), int(real.sum())
    n_cal = calibration["runs"] if calibration else 0
    acc = ~real
    return {
        "threshold": threshold if math.isfinite(threshold) else "inf",
        "threshold_source": "calibrated" if calibration else "given",
        "calibration": calibration,
        "always_real_runs": n, "real_runs": n_real, "calibration_runs": n_cal,
        "real_runs_total": n_real + n_cal, "saved_runs": n - n_real - n_cal,
        "saved_fraction": (n - n_real - n_cal) / n,
        "accepted": int(acc.sum()),
        "accepted_nmse_mean": float(err[acc].mean()) if acc.any() else None,
        "accepted_nmse_max": float(err[acc].max()) if acc.any() else None,
        "accepted_over_tolerance": int((err[acc] > cfg.tolerance).sum()),
        "all_nmse_mean": float(err.mean()), "real_nmse_mean": float(err[real].mean()) if real.any() else None,
        "spearman_uncertainty_nmse": _spearman(u, err),
        "calibration_spearman_uncertainty_nmse":
            _spearman(np.array(calibration["uncertainty"]), np.array(calibration["nmse"])) if calibration else None,
    }


def _spearman(u: np.ndarray, err: np.ndarray) -> float | None:
    """Rank correlation of uncertainty and error (None where undefined): does u order the errors?"""
    from scipy.stats import spearmanr

    if len(u) < 3 or np.ptp(u) == 0 or np.ptp(err) == 0:
        return None
    rho = float(spearmanr(u, err).statistic)
    return rho if math.isfinite(rho) else None
