"""The ``worldmodel`` command: one subcommand per user task.

Usage errors exit 2 with one line on stderr; data errors (bad files, existing outputs) exit 1 with one line;
Ctrl-C exits 130 and keeps every recording that was complete.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from pathlib import Path

from worldmodel import __version__


class UsageError(Exception):
    """Bad command-line usage: reported in one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, not argparse's usage block
        raise UsageError(f"{self.prog}: error: {message} (see '{self.prog} --help')")


def _checked(convert, ok, expected: str):
    """An argparse type: convert the text, then check the value; errors name what was expected."""
    def parse(text: str):
        try:
            value = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if not ok(value):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text}")
        return value
    return parse


_positive_int = _checked(int, lambda v: v >= 1, "a positive integer")
_nonneg_int = _checked(int, lambda v: v >= 0, "an integer >= 0")
_positive_float = _checked(float, lambda v: 0 < v < float("inf"), "a positive number")
_fraction = _checked(float, lambda v: 0 <= v <= 1, "a number within 0-1")
_nonneg_float = _checked(float, lambda v: 0 <= v < float("inf"), "a number >= 0")


def _shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected i/n such as 0/4, got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise argparse.ArgumentTypeError(f"expected i/n with 0 <= i < n, got {text}")
    return i, n


def _fault(text: str) -> str:
    from plants.reactor import faults

    if text in ("random", "none"):
        return text
    try:
        faults.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


REACTOR_DEFAULTS = {"fault": [], "fault_probability": 0.5, "sample_period_min": 0.1, "manipulated": "coolant_inlet",
                    "wavelengths": 128, "no_disturbances": False, "no_jacket": False}
"""Flags that only the reactor takes, with their defaults."""


def _add_simulate(sub) -> None:
    from plants.reactor import faults, policies

    p = sub.add_parser(
        "simulate", help="simulate plant runs and record each to an MCAP file",
        description="Simulate a campaign of plant runs (episodes); each is written to DIR/run-NNNNN.mcap. "
                    "PLANT is 'cstr' (the stirred-tank reactor), 'dmc:DOMAIN-TASK' (dm_control, e.g. "
                    "dmc:cartpole-swingup) or 'gym:ENV_ID' (Gymnasium, e.g. gym:Pendulum-v1).")
    p.add_argument("plant", metavar="PLANT", help="cstr, dmc:DOMAIN-TASK or gym:ENV_ID")
    p.add_argument("--runs", type=_positive_int, default=16, help="runs (episodes) in the campaign (default 16)")
    p.add_argument("--steps", type=_positive_int, default=600, help="samples per run (default 600)")
    p.add_argument("--seed", type=_nonneg_int, default=0,
                   help="campaign seed; run i depends on (seed, i) only (default 0)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default recordings/PLANT)")
    p.add_argument("--policy", default=None,
                   help=f"cstr: {', '.join(policies.KINDS + ('mixed',))} (default mixed: one per run); "
                        "dmc/gym: uniform, repeat, ou (default uniform)")
    p.add_argument("--workers", type=_positive_int, default=1, help="worker processes (default 1)")
    p.add_argument("--shard", type=_shard, default=(0, 1), metavar="i/n",
                   help="simulate only runs with index = i mod n, for cluster job arrays (default 0/1)")
    p.add_argument("--overwrite", action="store_true", help="replace recordings that already exist")
    p.add_argument("--pixels", action="store_true", help="dmc: also record camera frames (needs EGL or OSMesa)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    r = p.add_argument_group("reactor only")
    r.add_argument("--fault", type=_fault, action="append", default=None, metavar="SPEC",
                   help="fault for every run: 'random', or KIND[:MAGNITUDE][@ONSET_MIN] with KIND one of "
                        f"{', '.join(faults.KINDS)}; repeatable (default none)")
    r.add_argument("--fault-probability", type=_fraction, default=None,
                   help="share of runs faulted under 'random' (default 0.5)")
    r.add_argument("--sample-period-min", type=_positive_float, default=None,
                   help="sample period, minutes (default 0.1)")
    r.add_argument("--manipulated", choices=("coolant_inlet", "coolant_flow"), default=None,
                   help="the coolant variable the policy moves (default coolant_inlet)")
    r.add_argument("--wavelengths", type=int, default=None, help="spectrometer channels, 64-256 (default 128)")
    r.add_argument("--no-disturbances", action="store_true", default=None, help="hold the feed at nominal")
    r.add_argument("--no-jacket", action="store_true", default=None,
                   help="ideal jacket: the classic two-state reactor")
    r.add_argument("--live", type=_nonneg_float, default=None, metavar="SECONDS",
                   help="record as a live plant does: sample by sample, each flushed to the file, one every "
                        "SECONDS of wall time (0: as fast as it goes), one run after the other; watch it with "
                        "'worldmodel monitor CKPT FILE --follow'")


def _campaign_config(args):
    """The reactor campaign the flags describe; flags that are fine alone but not together are usage errors."""
    import dataclasses

    from plants.reactor import cstr, disturbances, policies, sensors
    from plants.reactor.simulate import ReactorCampaign

    try:
        return ReactorCampaign(
            steps=args.steps, sample_period_min=args.sample_period_min,
            plant=cstr.CSTRParams(jacket_dynamics=not args.no_jacket, manipulated=args.manipulated),
            policy=policies.PolicyConfig(kind=args.policy),
            disturbances=dataclasses.replace(disturbances.DisturbanceConfig(), enabled=not args.no_disturbances),
            sensors=sensors.SensorConfig(n_wavelengths=args.wavelengths),
            faults=tuple(args.fault), fault_probability=args.fault_probability)
    except ValueError as exc:
        raise UsageError(f"worldmodel simulate: error: {exc} (see 'worldmodel simulate --help')") from None


def _progress(total: int, desc: str, quiet: bool):
    from tqdm import tqdm

    # delay: no bar at all for a command that fails its checks or finishes at once
    return tqdm(total=total, desc=desc, unit="run", disable=quiet, file=sys.stderr, dynamic_ncols=True, delay=1.0)


def _usage(message: str) -> UsageError:
    return UsageError(f"worldmodel simulate: error: {message} (see 'worldmodel simulate --help')")


def cmd_simulate(args) -> int:
    if args.out is None:
        args.out = Path("recordings") / args.plant.replace(":", "-").replace("/", "-")
    if args.plant == "cstr":
        return _simulate_reactor(args)
    if args.plant.startswith(("dmc:", "gym:")):
        return _simulate_mujoco(args)
    raise _usage(f"unknown plant {args.plant!r}: use cstr, dmc:DOMAIN-TASK (e.g. dmc:cartpole-swingup) "
                 "or gym:ENV_ID (e.g. gym:Pendulum-v1)")


def _simulate_reactor(args) -> int:
    from plants.pool import shard_indices
    from plants.reactor import campaign, policies

    for name, default in REACTOR_DEFAULTS.items():
        if getattr(args, name) is None:
            setattr(args, name, default)
    args.policy = args.policy or "mixed"
    if args.policy not in policies.KINDS + ("mixed",):
        raise _usage(f"policy {args.policy!r} is not a reactor policy; choose from "
                     f"{', '.join(policies.KINDS + ('mixed',))}")
    if args.pixels:
        raise _usage("--pixels is for dm_control plants")
    if args.live is not None and args.workers > 1:
        raise _usage("--live records one run after the other; leave out --workers")
    cfg = _campaign_config(args)
    indices = shard_indices(args.runs, args.shard)
    start = time.perf_counter()
    bar = _progress(len(indices), f"simulate {args.plant}", args.quiet)
    try:
        summaries = campaign.run_campaign(cfg, args.out, args.runs, args.seed, workers=args.workers,
                                          shard=args.shard, overwrite=args.overwrite, progress=bar.update,
                                          pace_s=args.live)
    finally:
        bar.close()
    faulted = sum(bool(s["faults"]) for s in summaries)
    runaways = sum(s["runaway"] for s in summaries)
    print(f"wrote {len(summaries)} runs x {args.steps} steps to {args.out} in {time.perf_counter() - start:.1f} s "
          f"({faulted} with faults, {runaways} with a runaway above {cfg.safety_limit_K:g} K)")
    return 0


def _simulate_mujoco(args) -> int:
    reactor_flags = [f"--{n.replace('_', '-')}" for n in REACTOR_DEFAULTS if getattr(args, n) is not None]
    if reactor_flags:
        raise _usage(f"{', '.join(reactor_flags)} only apply to the reactor (cstr)")
    from plants.pool import shard_indices
    from plants.mujoco import plants as mujoco_plants

    policy = args.policy or "uniform"
    try:
        mujoco_plants.parse_plant(args.plant)
        if policy not in mujoco_plants.POLICIES:
            raise ValueError(f"policy {policy!r} is not an exploration policy; choose from "
                             f"{', '.join(mujoco_plants.POLICIES)}")
    except ValueError as exc:
        raise _usage(str(exc)) from None
    indices = shard_indices(args.runs, args.shard)
    start = time.perf_counter()
    bar = _progress(len(indices), f"simulate {args.plant}", args.quiet)
    try:
        summaries = mujoco_plants.run_campaign(args.plant, args.out, args.runs, args.steps, args.seed, policy=policy,
                                               workers=args.workers, shard=args.shard, overwrite=args.overwrite,
                                               progress=bar.update, pixels=args.pixels)
    except ValueError as exc:  # run_campaign checks its arguments against the plant before writing anything
        raise _usage(str(exc)) from None
    finally:
        bar.close()
    steps = sum(s["steps"] for s in summaries)
    mean_return = sum(s["return"] for s in summaries) / max(1, len(summaries))
    print(f"wrote {len(summaries)} episodes ({steps} steps) to {args.out} in {time.perf_counter() - start:.1f} s "
          f"(mean return {mean_return:.3g})")
    return 0


def _add_info(sub) -> None:
    p = sub.add_parser("info", help="describe recordings: channels, counts, duration, metadata, faults",
                       description="Describe one recording, or every recording in a folder.")
    p.add_argument("path", type=Path, help="an .mcap file or a folder of them")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument("--all", action="store_true", help="for a folder, list every run (default: the first 20)")


def _describe(rec) -> dict:
    meta = rec.metadata
    return {
        "path": rec.path, "format_version": meta.get("format_version"), "plant": meta.get("plant"),
        "run_index": meta.get("run_index"), "seed": meta.get("seed"), "steps": meta.get("steps"),
        "sample_period_s": meta.get("sample_period_s"), "duration_s": rec.duration_s, "policy": meta.get("policy"),
        "faults": meta.get("faults", []), "truncated": rec.truncated, "warnings": rec.warnings,
        "channels": [{"topic": t, "schema": rec.schemas.get(t, ""), "messages": n,
                      "role": rec.channels[t].role if t in rec.channels else None,
                      "fields": ({f.name: {"unit": f.unit, "shape": list(f.shape)} for f in rec.channels[t].spec.fields}
                                 if t in rec.channels else None)} for t, n in sorted(rec.message_counts.items())],
        "events": [{k: v for k, v in e.items() if k != "topic"} for e in rec.events],
        "return": next((float(c.data["reward"].sum()) for c in rec.channels.values() if c.role == "reward"), None),
        "versions": meta.get("versions", {}),
    }


def _duration(seconds: float) -> str:
    if seconds >= 3600:
        return f"{seconds / 3600:.2f} h"
    return f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.1f} s"


def _print_run(d: dict) -> None:
    print(f"{d['path']}")
    print(f"  plant {d['plant']}  run {d['run_index']}  seed {d['seed']}  policy {d['policy']}  "
          f"format {d['format_version']}")
    period = d["sample_period_s"] or 0
    print(f"  {d['steps']} steps every {period:g} s, duration {_duration(d['duration_s'])}"
          + ("  (TRUNCATED)" if d["truncated"] else ""))
    print("  channels:")
    for c in d["channels"]:
        fields = ", ".join(f"{n}{'[' + 'x'.join(map(str, f['shape'])) + ']' if f['shape'] else ''}"
                           f"{' ' + f['unit'] if f['unit'] else ''}" for n, f in (c["fields"] or {}).items())
        print(f"    {c['topic']:<16} {c['schema']:<26} {c['role'] or '':<12} {c['messages']:>6} msgs  {fields}")
    if d["return"] is not None:
        print(f"  return (sum of rewards): {d['return']:.4g}")
    if d["plant"] == "cstr" and d["faults"]:
        print("  faults:")
        for f in d["faults"]:
            target = f" on {f['sensor']}" if f["kind"].startswith("sensor") else ""
            print(f"    {f['kind']}{target} from t = {f['onset_min']:.2f} min, magnitude {f['magnitude']:.4g}")
    elif d["plant"] == "cstr":
        print("  faults: none")
    runaway = [e for e in d["events"] if e.get("kind") == "runaway"]
    if runaway:
        print(f"  runaway: T = {runaway[0]['magnitude']:.1f} K at t = {runaway[0]['t_s'] / 60:.2f} min")
    for w in d["warnings"]:
        print(f"  warning: {w}")


def cmd_info(args) -> int:
    from plants.recording import RecordingError, find, read

    files = find(args.path)
    runs, errors = [], []
    for f in files:
        try:
            runs.append(_describe(read(f, check_finite=True)))
        except RecordingError as exc:
            if len(files) == 1:
                raise
            errors.append(str(exc))
    if args.json:
        print(json.dumps({"runs": runs, "errors": errors} if args.path.is_dir() else runs[0], indent=1, default=str))
    elif not args.path.is_dir():
        _print_run(runs[0])
    else:
        _print_folder(args.path, runs, errors, args.all)
    warnings = [w for r in runs for w in r["warnings"]]
    if errors:
        print(f"worldmodel info: error: {len(errors)} unreadable file(s), first: {errors[0]}", file=sys.stderr)
    elif warnings:
        more = f" (and {len(warnings) - 1} more)" if len(warnings) > 1 else ""
        print(f"worldmodel info: warning: {warnings[0]}{more}", file=sys.stderr)
    return 1 if errors or warnings else 0


def _print_folder(path, runs, errors, show_all) -> None:
    from collections import Counter

    print(f"{path}: {len(runs)} recordings" + (f", {len(errors)} unreadable" if errors else ""))
    if not runs:
        return
    first = runs[0]
    total = sum(c["messages"] for r in runs for c in r["channels"])
    print(f"  plant {first['plant']}, format {first['format_version']}, {total} messages, "
          f"{_duration(sum(r['duration_s'] for r in runs))} simulated")
    print("  channels: " + ", ".join(f"{c['topic']} ({c['schema']})" for c in first["channels"]))
    policies = Counter(r["policy"] for r in runs)
    print("  policies: " + ", ".join(f"{k} {v}" for k, v in sorted(policies.items())))
    if first["plant"] == "cstr":
        fault_kinds = Counter(f["kind"] for r in runs for f in r["faults"])
        print("  faults: " + (", ".join(f"{k} {v}" for k, v in sorted(fault_kinds.items())) or "none")
              + f"; runs without a fault {sum(not r['faults'] for r in runs)}")
        print(f"  runaways: {sum(any(e.get('kind') == 'runaway' for e in r['events']) for r in runs)}")
    returns = [r["return"] for r in runs if r["return"] is not None]
    if returns:
        print(f"  returns: mean {sum(returns) / len(returns):.4g}, min {min(returns):.4g}, max {max(returns):.4g}")
    shown = runs if show_all else runs[:20]
    for r in shown:
        if r["plant"] == "cstr":
            faults = ",".join(f["kind"] for f in r["faults"]) or "-"
            runaway = "runaway" if any(e.get("kind") == "runaway" for e in r["events"]) else ""
            what = f"faults {faults:<16} {runaway}"
        else:
            what = f"return {r['return']:.4g}" if r["return"] is not None else ""
        print(f"    {Path(r['path']).name}  {r['steps']} steps  {r['policy']:<8} {what}"
              + (" TRUNCATED" if r["truncated"] else ""))
    if len(runs) > len(shown):
        print(f"    ... {len(runs) - len(shown)} more (--all lists them)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="worldmodel", description="World models for scientific monitoring: simulate plants into "
                                                    "MCAP logs, train world models on them, evaluate them against "
                                                    "baselines, write Rerun rollouts, monitor runs for faults.")
    parser.add_argument("--version", action="version", version=f"worldmodel {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    _add_simulate(sub)
    _add_info(sub)
    for name, module in _MODEL_COMMANDS.items():
        getattr(importlib.import_module(f".{module}", __package__), f"add_{name}")(sub)
    return parser


# subcommand -> module that defines add_<name>(sub) and cmd_<name>(args); imported when used (torch is slow to load)
_MODEL_COMMANDS = {"train": "train", "evaluate": "evaluate", "rollout": "rollout", "whatif": "rollout",
                   "monitor": "monitor", "explore": "explore", "demo": "demo", "bench": "train"}


def _model_command(name: str):
    def run(args) -> int:
        module = importlib.import_module(f".{_MODEL_COMMANDS[name]}", __package__)
        return getattr(module, f"cmd_{name}")(args)
    return run


COMMANDS = {"simulate": cmd_simulate, "info": cmd_info,
            **{name: _model_command(name) for name in _MODEL_COMMANDS}}


def main(argv: list[str] | None = None) -> int:
    from plants.recording import RecordingError

    from worldmodel.errors import CheckpointError, DataError, TrainError

    try:
        args = build_parser().parse_args(argv)
        if args.command is None:
            raise UsageError("worldmodel: error: a command is needed: " + ", ".join(COMMANDS)
                             + " (see 'worldmodel --help')")
        return COMMANDS[args.command](args)
    except UsageError as exc:
        print(exc, file=sys.stderr)
        return 2
    except (RecordingError, DataError, TrainError, CheckpointError, FileExistsError, ValueError, OSError,
            RuntimeError) as exc:
        print(f"worldmodel: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("worldmodel: interrupted; recordings that were complete are kept", file=sys.stderr)
        return 130

