"""The real plant's side of the workbench loop: the plant's present (the start), the candidate experiments'
campaigns, and their real runs, recorded through plants.reactor.recording's MCAP writer and read back with
plants.recording, as a user's data would be."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plants.pool import run_path
from plants.reactor import recording, simulate
from plants.recording import Columns, Recording, read
from worldmodel.errors import DataError


@dataclass
class Start:
    """The plant's present: what the model observes and where the candidate experiments begin."""

    source: str
    """The recording the context comes from."""
    base: simulate.ReactorCampaign | None
    """The plant configuration the candidates inherit (policy ranges, sample period, sensors, disturbances)."""
    obs: np.ndarray
    """(C, O) float32 readings o_0 .. o_{C-1}, physical units, in the model's column order."""
    action: np.ndarray
    """(C, A) float32 actions a_0 .. a_{C-1} (a_{C-1} is not used: the candidates replace it)."""
    x: dict[str, float]
    """True state at t_{C-1}: Ca_mol_per_L, Cb_mol_per_L (mol/L), T_K, Tj_K (K)."""


@dataclass
class Candidate:
    index: int
    """Run index in the campaign (seed, index)."""
    kind: str
    """Coolant policy: prbs, sine or constant."""
    campaign: simulate.ReactorCampaign
    action: np.ndarray
    """(H, A) float32 planned actions a'_0 .. a'_{H-1}, the policy's commanded coolant input."""


def readings(rec: Recording, columns, action_topics) -> tuple[np.ndarray, np.ndarray]:
    """A recording's observations (T, O) in the model's ``columns`` (:class:`plants.recording.Columns` or its
    stored form) and actions (T, A)."""
    obs = []
    for c in Columns.of(columns):
        values = rec.channel(c.topic).data.get(c.field)
        if values is None or values.reshape(len(values), -1).shape[1] != c.size:
            raise DataError(f"{rec.path}: {c.topic} field {c.field} of size {c.size} is not there; the recording's "
                            "channels differ from the checkpoint's")
        obs.append(values.reshape(len(values), -1))
    action = [rec.channel(t).matrix() for t in action_topics]
    n = min(len(x) for x in obs + action)
    return (np.concatenate([x[:n] for x in obs], 1).astype(np.float32),
            np.concatenate([x[:n] for x in action], 1).astype(np.float32))


def start_from_recording(path, columns, action_topics, context: int) -> Start:
    """The start from a reactor recording: its first ``context`` readings and its true state at t_{C-1}."""
    rec = read(path)
    if rec.metadata.get("plant") != recording.PLANT:
        raise DataError(f"{path}: explore runs reactor (cstr) experiments; this recording is of "
                        f"{rec.metadata.get('plant')!r}")
    try:
        base = recording.config_from_dict(rec.metadata["config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"{path}: its campaign configuration is not readable by this version "
                        f"({type(exc).__name__})") from None
    obs, action = readings(rec, columns, action_topics)
    if len(obs) < context:
        raise DataError(f"{path}: {len(obs)} samples, fewer than the {context} context steps; lower --context")
    state = rec.channel("/cstr/state").data
    x = {k: float(state[k][context - 1]) for k in ("Ca_mol_per_L", "Cb_mol_per_L", "T_K", "Tj_K")}
    return Start(str(path), base, obs[:context], action[:context], x)


def simulated_start(columns, action_topics, context: int, seed: int, out_dir) -> Start:
    """A start of our own: run 0 of a ``context``-sample campaign at one constant coolant input, recorded to
    out_dir/run-00000.mcap: the reactor's default configuration with the checkpoint's spectrometer size and a
    nominal feed (no disturbances), which the candidates inherit."""
    from plants.reactor import disturbances, sensors

    sizes = {c.key: c.size for c in Columns.of(columns)}
    if ("/cstr/spectrum", "absorbance") not in sizes:
        raise DataError("explore runs reactor (cstr) experiments; this checkpoint was trained on "
                        f"{', '.join(sorted({t for t, _ in sizes}))}")
    # a nominal feed keeps Ca + Cb = Caf, so the candidates' pinned initial state is exactly x_{C-1}, and the
    # candidates see the same feed as the context did
    base = simulate.ReactorCampaign(sensors=sensors.SensorConfig(n_wavelengths=sizes["/cstr/spectrum", "absorbance"]),
                                    disturbances=disturbances.DisturbanceConfig(enabled=False))
    cfg = dataclasses.replace(base, steps=context, policy=dataclasses.replace(base.policy, kind="constant"))
    run = simulate.simulate(cfg, seed, [0])[0]
    path = run_path(out_dir, 0)
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    recording.write_run(cfg, run, path, seed, 1)
    return dataclasses.replace(start_from_recording(path, columns, action_topics, context), base=base)


def candidate_campaign(start: Start, kind: str, horizon: int) -> simulate.ReactorCampaign:
    """The start's plant, fault-free, with ``kind`` coolant schedules of H + 1 samples from x_{C-1}.

    Cb is set by the campaign as Caf - Ca (exact without feed disturbances); the feed disturbances start afresh.
    """
    Ca, T, Tj = start.x["Ca_mol_per_L"], start.x["T_K"], start.x["Tj_K"]
    initial = simulate.InitialStateConfig(Ca_mol_per_L=(Ca, Ca), T_K=(T, T), Tj_below_T_K=(T - Tj, T - Tj))
    return dataclasses.replace(start.base, steps=horizon + 1, policy=dataclasses.replace(start.base.policy, kind=kind),
                               faults=(), initial=initial)


def candidate_initial_state(start: Start) -> dict[str, float]:
    """Where the candidates begin: x_{C-1}, except Cb = Caf - Ca (nominal Caf), the campaign's convention."""
    Ca = start.x["Ca_mol_per_L"]
    return {**start.x, "Cb_mol_per_L": max(start.base.plant.Caf_mol_per_L - Ca, 0.0)}


def simulate_candidates(cands: list[Candidate], out_dir, seed: int, campaign_runs: int, progress=None) -> dict:
    """Run the real simulator for candidates, one MCAP file each in out_dir; {index: path}."""
    paths = {}
    if not cands:
        return paths
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    for kind in sorted({c.kind for c in cands}):
        group = [c for c in cands if c.kind == kind]
        for run in simulate.simulate(group[0].campaign, seed, [c.index for c in group]):
            path = run_path(out_dir, run.plan.index)
            recording.write_run(group[0].campaign, run, path, seed, campaign_runs)
            paths[run.plan.index] = path
            if progress:
                progress(1)
    return paths


def recorded_truth(c: Candidate, path, columns, action_topics, horizon: int) -> np.ndarray:
    """The experiment's readings o'_1 .. o'_H (H, O) from its recording; checks the recorded actions."""
    obs, action = readings(read(path), columns, action_topics)
    if len(obs) < horizon + 1 or not np.array_equal(action[:horizon], c.action):
        raise DataError(f"{path}: the recorded run is not the planned experiment (length or actions differ)")
    return obs[1:horizon + 1]
