"""Reactor runs as MCAP recordings: the channels (action, sensors, spectrum, true state, events), the run's
metadata (seed, faults, initial state, the whole campaign config) and the writing of one run to one file.

Byte layout by ``plants.recording``; the channels are documented in docs/recording-format.md and :func:`channels`.
A recording's ``config`` metadata turns back into the campaign that recorded it (:func:`config_from_dict`).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from plants import __version__, provenance
from plants.pool import deferred_interrupt
from plants.recording import ChannelSpec, FieldSpec, RecordingWriter
from . import cstr, disturbances, policies, sensors
from .simulate import InitialStateConfig, ReactorCampaign, RunResult, measure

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
    return plan_metadata(cfg, run.plan, seed, runs)


def plan_metadata(cfg: ReactorCampaign, pl, seed: int, runs: int, provenance: bool = True) -> dict:
    """The metadata of the run planned as ``pl`` (``simulate.plan``): known before it is simulated. provenance
    False: without the versions and the writer (slow to look up)."""
    chans = channels(cfg)
    meta = {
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
    }
    if provenance:
        meta.update(versions=versions("scipy", "mcap", "protobuf"), writer=f"plants {__version__}")
    return meta


def write_run(cfg: ReactorCampaign, run: RunResult, path: Path, seed: int, runs: int,
              pace_s: float | None = None, overwrite: bool = True) -> None:
    """Record one simulated run to ``path`` (atomically: under a temporary name, renamed at the end).

    pace_s None: all at once. Otherwise as a live recorder writes: sample by sample, every sample's messages (and
    the events that happen in its interval) flushed together, one sample every ``pace_s`` seconds of wall time (0:
    as fast as it goes), so that ``worldmodel monitor --follow`` sees each sample as it arrives. The messages are
    the same either way; only their order in the file and its chunking differ. Ctrl-C during a live recording
    finishes the file with the samples written so far (under its final name), then re-raises. overwrite False:
    FileExistsError rather than replace a file at ``path`` (one that appeared meanwhile too).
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
    with (deferred_interrupt(pace_s is not None) as interrupted,
          RecordingWriter(path, run_metadata(cfg, run, seed, runs), library=f"plants {__version__}",
                          overwrite=overwrite) as w):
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
