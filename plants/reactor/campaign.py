"""Reactor campaigns: simulate many runs in worker processes and record each to its own MCAP file.

Run ``i`` of a campaign is written to ``run-{i:05d}.mcap``. Runs are simulated in chunks (vectorised), chunks are
spread over worker processes, and ``shard=(i, n)`` keeps only the runs whose index is i modulo n, so a cluster job
array of n tasks writes disjoint files into one folder. Every run depends only on (seed, index): the files'
arrays are identical whatever the worker count, chunking or sharding.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
from contextlib import contextmanager, nullcontext
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from functools import partial
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from plants import __version__, provenance
from . import cstr, disturbances, policies, sensors
from plants.recording import ChannelSpec, FieldSpec, RecordingWriter
from .simulate import InitialStateConfig, ReactorCampaign, RunResult, measure, simulate

PLANT = "cstr"

_SENSOR_DOCS = {
    "T_K": "reactor temperature",
    "Tj_K": "jacket temperature",
    "P_kPa": "headspace pressure (inert gas + water vapour, Antoine)",
    "coolant_flow_L_per_min": "coolant flow delivered over the interval before this sample",
    "coolant_inlet_K": "coolant temperature at the jacket inlet over the interval before this sample",
}
_STATE_FIELDS = (
    ("Ca_mol_per_L", "mol/L", "concentration of A"),
    ("Cb_mol_per_L", "mol/L", "concentration of B"),
    ("T_K", "K", "reactor temperature"),
    ("Tj_K", "K", "jacket temperature"),
    ("Tf_K", "K", "feed temperature (disturbance)"),
    ("Caf_mol_per_L", "mol/L", "feed concentration of A (disturbance)"),
    ("k_factor", "1", "k0 multiplier: deactivation spikes and catalyst decay"),
    ("UA_factor", "1", "UA multiplier: mixing events and fouling"),
    ("coolant_inlet_K", "K", "coolant inlet temperature actually applied from this sample to the next"),
    ("coolant_flow_L_per_min", "L/min", "coolant flow actually applied from this sample to the next"),
)
_UNITS = {"K": "K", "kPa": "kPa", "L_per_min": "L/min", "mol_per_L": "mol/L"}


def _unit(name: str) -> str:
    return next((u for suffix, u in _UNITS.items() if name.endswith("_" + suffix)), "")


def channels(cfg: ReactorCampaign) -> dict[str, ChannelSpec]:
    """The reactor's channels: action, sensors, spectrum, state, events (topic -> spec)."""
    manipulated = "coolant_inlet_K" if cfg.plant.manipulated == "coolant_inlet" else "coolant_flow_L_per_min"
    s = cfg.sensors
    return {
        "action": ChannelSpec("/cstr/action", "cstr.Action", "action", (
            FieldSpec(manipulated, _unit(manipulated), doc="coolant input commanded by the policy"),),
            doc="manipulated input, held from this sample to the next"),
        "sensors": ChannelSpec("/cstr/sensors", "cstr.Sensors", "observation", tuple(
            FieldSpec(n, _unit(n), doc=f"{_SENSOR_DOCS[n]}; noise sigma {s.sigma(n)} {_unit(n)}")
            for n in sensors.SCALARS), doc="scalar instrument readings"),
        "spectrum": ChannelSpec("/cstr/spectrum", "cstr.Spectrum", "observation", (
            FieldSpec("absorbance", "AU", (s.n_wavelengths,), "float32",
                      doc=f"Beer-Lambert absorbance; noise sigma {s.spectrum_sigma_AU} AU"),),
            doc="absorbance spectrum", extra=(("wavelengths_nm", json.dumps(s.wavelengths_nm.round(4).tolist())),)),
        "state": ChannelSpec("/cstr/state", "cstr.State", "state", tuple(
            FieldSpec(n, u, doc=d) for n, u, d in _STATE_FIELDS), doc="true hidden state, for evaluation only"),
        "events": ChannelSpec("/events", "worldmodel.Event", "event", (
            FieldSpec("kind", dtype="string", doc="'fault' or 'runaway'"),
            FieldSpec("name", dtype="string", doc="fault kind, or 'runaway'"),
            FieldSpec("magnitude", doc="fault magnitude, or the temperature at the crossing"),
            FieldSpec("unit", dtype="string", doc="unit of magnitude"),
            FieldSpec("target", dtype="string", doc="sensor field that a sensor fault corrupts")),
            doc="ground truth: fault onsets and runaway crossings"),
    }


def versions(*packages: str) -> dict[str, str]:
    """Versions of python, numpy, plants and the named distributions, for a recording's metadata."""
    return provenance.versions("python", "numpy", "plants", *packages)


def config_dict(cfg: ReactorCampaign) -> dict:
    return json.loads(json.dumps(asdict(cfg)))


def config_from_dict(d: dict) -> ReactorCampaign:
    """Inverse of ``config_dict``: a recording's metadata ``config`` -> the campaign that recorded it."""
    tup = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    return ReactorCampaign(
        **{k: v for k, v in tup.items() if k not in ("plant", "policy", "disturbances", "sensors", "initial")},
        plant=cstr.CSTRParams(**d["plant"]), policy=policies.PolicyConfig(**d["policy"]),
        disturbances=disturbances.DisturbanceConfig(**d["disturbances"]), sensors=sensors.SensorConfig(**d["sensors"]),
        initial=InitialStateConfig(**{k: tuple(v) for k, v in d["initial"].items()}))


def run_metadata(cfg: ReactorCampaign, run: RunResult, seed: int, runs: int) -> dict:
    chans = channels(cfg)
    pl = run.plan
    return {
        "plant": PLANT,
        "run_index": pl.index,
        "campaign_runs": runs,
        "seed": seed,
        "steps": cfg.steps,
        "sample_period_s": cfg.sample_period_min * 60.0,
        "policy": pl.policy,
        "faults": [asdict(f) for f in pl.faults],
        "initial_state": dict(zip(("Ca_mol_per_L", "Cb_mol_per_L", "T_K", "Tj_K"), pl.x0.tolist())),
        "config": config_dict(cfg),
        "observation_channels": [c.topic for c in chans.values() if c.role == "observation"],
        "action_channels": [c.topic for c in chans.values() if c.role == "action"],
        "state_channels": [c.topic for c in chans.values() if c.role == "state"],
        "versions": versions("scipy", "mcap", "protobuf"),
        "writer": f"plants {__version__}",
    }


def write_run(cfg: ReactorCampaign, run: RunResult, path: Path, seed: int, runs: int,
              pace_s: float | None = None) -> None:
    """Record one simulated run to ``path`` (atomically: under a temporary name, renamed at the end).

    pace_s None: all at once. Otherwise as a live recorder writes: sample by sample, every sample's messages (and
    the events that happen in its interval) flushed together, one sample every ``pace_s`` seconds of wall time (0:
    as fast as it goes), so that ``worldmodel monitor --follow`` sees each sample as it arrives. The messages are
    the same either way; only their order in the file and its chunking differ. Ctrl-C during a live recording
    finishes the file with the samples written so far (under its final name), then re-raises.
    """
    from foxglove_schemas_protobuf.Log_pb2 import Log

    chans = channels(cfg)
    readings, spectrum = measure(cfg, run)
    t_ns = np.round(run.t_min * 60e9).astype(np.int64)
    columns = [(chans["action"], {chans["action"].fields[0].name: run.action}), (chans["sensors"], readings),
               (chans["spectrum"], {"absorbance": spectrum}), (chans["state"], run.state)]
    events = chans["events"]

    def write_events(w, evs) -> None:
        for e in evs:
            t = int(round(e["t_min"] * 60e9))
            w.write_message(events, t, events.message_class(
                kind=e["kind"], name=e["name"], magnitude=e["magnitude"], unit=e["unit"], target=e["target"]))
            log = Log(level=Log.WARNING if e["kind"] == "fault" else Log.ERROR, name=PLANT,
                      message=f"{e['kind']}: {e['name']} magnitude {e['magnitude']:.4g} {e['unit']}".rstrip())
            log.timestamp.FromNanoseconds(t)
            w.write_message("/log", t, log)

    # live: Ctrl-C lands between samples, never inside a message, and the file is finished with what it holds
    live = _deferred_interrupt() if pace_s is not None else nullcontext(_Flag())
    with live as interrupted, RecordingWriter(path, run_metadata(cfg, run, seed, runs),
                                              library=f"plants {__version__}") as w:
        for spec, cols in columns:
            if pace_s is None:  # all at once, channel by channel (a file cut short holds those it got to)
                w.write_columns(spec, t_ns, cols)
            else:
                w.channel(spec)
        w.channel(events)
        w.foreign_channel("/log", Log, "log", doc="the events as human-readable lines (Foxglove Log panel)")
        if pace_s is None:
            write_events(w, run.events)
            return
        step = np.searchsorted(t_ns, [int(round(e["t_min"] * 60e9)) for e in run.events], side="right") - 1
        start = time.monotonic()
        for k in range(len(t_ns)):
            for spec, cols in columns:
                w.write_columns(spec, t_ns[k:k + 1], {n: v[k:k + 1] for n, v in cols.items()})
            write_events(w, [e for e, s in zip(run.events, step) if max(s, 0) == k])
            w.flush()
            while not interrupted and (wait := start + (k + 1) * pace_s - time.monotonic()) > 0:
                time.sleep(min(wait, 0.05))
            if interrupted:
                break
    if interrupted:
        raise KeyboardInterrupt


class _Flag:
    def __init__(self) -> None:
        self.set = False

    def __bool__(self) -> bool:
        return self.set


@contextmanager
def _deferred_interrupt():
    """A flag that Ctrl-C (SIGINT) sets instead of raising, for the duration. Off the main thread, where no handler
    can be installed, SIGINT raises as usual."""
    flag = _Flag()
    try:
        previous = signal.signal(signal.SIGINT, lambda signum, frame: setattr(flag, "set", True))
    except ValueError:  # not the main thread
        yield flag
        return
    try:
        yield flag
    finally:
        signal.signal(signal.SIGINT, previous)


def run_path(out_dir: Path, index: int) -> Path:
    return Path(out_dir) / f"run-{index:05d}.mcap"


def shard_indices(runs: int, shard: tuple[int, int] = (0, 1)) -> list[int]:
    i, n = shard
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"shard must be i/n with 0 <= i < n, got {i}/{n}")
    return list(range(i, runs, n))


def _simulate_and_write(cfg: ReactorCampaign, seed: int, runs: int, indices: list[int], out_dir: str,
                        pace_s: float | None = None) -> list[dict]:
    summaries = []
    for run in simulate(cfg, seed, indices):
        write_run(cfg, run, run_path(Path(out_dir), run.plan.index), seed, runs, pace_s)
        summaries.append({"index": run.plan.index, "policy": run.plan.policy,
                          "faults": [f.kind for f in run.plan.faults],
                          "runaway": any(e["kind"] == "runaway" for e in run.events),
                          "T_max_K": float(run.state["T_K"].max())})
    return summaries


def _chunks(indices: list[int], workers: int, chunk: int | None) -> list[list[int]]:
    if chunk is None:
        chunk = max(1, min(100, math.ceil(len(indices) / max(1, 4 * workers))))
    return [indices[i:i + chunk] for i in range(0, len(indices), chunk)]


def check_output(out_dir: str | os.PathLike, indices: list[int], overwrite: bool) -> Path:
    """The output folder, after making sure no existing recording would be replaced (unless ``overwrite``)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out} exists and is not a folder")
    existing = [run_path(out, i) for i in indices if run_path(out, i).exists()]
    if existing and not overwrite:
        raise FileExistsError(f"{existing[0]} already exists ({len(existing)} of the {len(indices)} files); "
                              f"choose another --out or pass --overwrite")
    return out


def run_chunks(work, tasks: list[list[int]], workers: int, progress=None) -> list[dict]:
    """Run ``work(task) -> summaries`` for every task, here or in spawned worker processes; sorted summaries.

    work must be picklable (a module-level function, or a functools.partial of one). On any error or Ctrl-C the
    pending tasks are cancelled; files the finished tasks wrote stay (each one is written atomically).
    """
    summaries: list[dict] = []
    if workers <= 1:
        for task in tasks:
            result = work(task)
            summaries += result
            if progress:
                progress(len(result))
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            futures = [pool.submit(work, task) for task in tasks]
            try:
                for fut in as_completed(futures):
                    result = fut.result()
                    summaries += result
                    if progress:
                        progress(len(result))
            except BaseException:
                for fut in futures:
                    fut.cancel()
                raise
    return sorted(summaries, key=lambda s: s["index"])


def run_campaign(cfg: ReactorCampaign, out_dir: str | os.PathLike, runs: int, seed: int, workers: int = 1,
                 shard: tuple[int, int] = (0, 1), overwrite: bool = False, progress=None,
                 chunk: int | None = None, pace_s: float | None = None) -> list[dict]:
    """Simulate and record runs ``shard_indices(runs, shard)`` into ``out_dir``; returns one summary per run.

    progress: optional callable(n_runs_done). Refuses to replace existing recordings unless ``overwrite``.
    pace_s: record live, one sample every pace_s seconds (``write_run``), one run after the other in this process.
    """
    indices = shard_indices(runs, shard)
    out = check_output(out_dir, indices, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    work = partial(_simulate_and_write, cfg, seed, runs, out_dir=str(out), pace_s=pace_s)
    if pace_s is not None:
        workers, chunk = 1, 1
    return run_chunks(work, _chunks(indices, workers, chunk), workers, progress)
