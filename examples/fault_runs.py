"""The runs of the fault-detection example (``fault_detection.py``): the campaign, the normal runs, the fault
scenarios and each fault run's fault-free twin, recorded to MCAP (kept with ``--reuse``), and the arrays the
detectors read from them. Shapes: T steps, O observation columns, A action columns."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from plants.reactor import campaign, faults, policies, recording, simulate
from plants.recording import Columns
from worldmodel import progress


def scenarios(kinds, onsets: int, duration_min: float, seed: int) -> list[tuple[str, float | None, float]]:
    """(kind, magnitude or None, onset_min) of every fault run: two magnitudes per kind, random onsets."""
    rng = np.random.default_rng([seed, 7])
    out = []
    for kind in kinds:
        lo, hi = faults.KINDS[kind][1]
        mags = [None, None] if lo == hi else [lo, hi]
        for m in mags:
            for _ in range(onsets):
                out.append((kind, m, float(np.round(rng.uniform(0.2, 0.7) * duration_min, 2))))
    return out


def campaign_config(args) -> simulate.ReactorCampaign:
    """Every run's campaign, without faults."""
    policy = policies.PolicyConfig(args.policy, setpoint_low_K=args.setpoint_low, setpoint_high_K=args.setpoint_high)
    return simulate.ReactorCampaign(steps=args.steps, policy=policy)


def simulate_all(args, out: Path) -> dict[str, list[Path]]:
    """Record the normal and fault campaigns, and each fault run's fault-free twin (the same run index and seed:
    the same disturbances and sensor noise) for the detectability bound; skipped where they exist with --reuse."""
    base = campaign_config(args)
    plan = {"normal": (args.train_runs, args.seed), "normal-test": (args.test_normal_runs, args.seed + 1),
            "normal-calibration": (args.calibration_runs, args.seed + 3)}
    paths = {name: more_normal(args, out, name, seed, runs) for name, (runs, seed) in plan.items()}
    specs = scenarios(args.kinds, args.onsets, base.duration_min, args.seed)
    paths["faults"], paths["fault-free"] = [], []
    for j, (kind, mag, onset) in enumerate(progress.bar(specs, desc="fault runs")):
        spec = f"{kind}{'' if mag is None else f':{mag:g}'}@{onset:g}"
        name = f"{kind}-{'x' if mag is None else f'{mag:g}'}-{j:03d}.mcap"
        for folder, cfg in (("faults", dataclasses.replace(base, faults=(spec,))), ("fault-free", base)):
            path = out / folder / name
            if not (args.reuse and path.is_file()):
                run = simulate.simulate(cfg, args.seed + 2, [j])[0]
                recording.write_run(cfg, run, path, args.seed + 2, len(specs))
            paths[folder].append(path)
    return paths


def more_normal(args, out: Path, name: str, seed: int, runs: int) -> list[Path]:
    """``runs`` more fault-free runs of the campaign in OUT/name (kept with --reuse where that many are there)."""
    folder = out / name
    if runs <= 0:
        return []
    if not (args.reuse and folder.is_dir() and len(list(folder.glob("run-*.mcap"))) == runs):
        campaign.run_campaign(campaign_config(args), folder, runs, seed, workers=args.workers, overwrite=True)
    return sorted(folder.glob("run-*.mcap"))


def fault_effect(obs: np.ndarray, twin, describe: dict, sensors) -> np.ndarray:
    """(T, O) what the fault changed in every reading, in units of the reading's noise sigma: the fault run's
    readings obs (T, O) minus those of its fault-free twin (a recording)."""
    sigma = np.concatenate([np.full(c.size, sensors.sigma(c.field)) for c in Columns.of(describe["columns"])])
    other = arrays(twin, describe)[0]
    n = min(len(obs), len(other))
    return (obs[:n] - other[:n]) / sigma


def arrays(rec, describe: dict) -> tuple[np.ndarray, np.ndarray]:
    """obs (T, O), action (T, A) of a recording in the checkpoint's column order."""
    obs = np.concatenate([rec.channel(t).matrix() for t in describe["obs_topics"]], 1)
    act = np.concatenate([rec.channel(t).matrix() for t in describe["action_topics"]], 1)
    n = min(len(obs), len(act))
    return obs[:n], act[:n]
