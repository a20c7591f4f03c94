"""``worldmodel simulate``: a campaign of plant runs, one MCAP file each.

The reactor's flags map onto :class:`plants.reactor.simulate.ReactorCampaign`, run by
:func:`plants.reactor.campaign.run_campaign`; the MuJoCo plants' onto :func:`plants.mujoco.plants.run_campaign`.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from worldmodel import progress

from .args import UsageError, fraction, nonneg_float, nonneg_int, positive_float, positive_int, shard, usage_error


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


def add_simulate(sub) -> None:
    from plants.reactor import faults, policies

    p = sub.add_parser(
        "simulate", help="simulate plant runs and record each to an MCAP file",
        description="Simulate a campaign of plant runs (episodes); each is written to DIR/run-NNNNN.mcap. "
                    "PLANT is 'cstr' (the stirred-tank reactor), 'dmc:DOMAIN-TASK' (dm_control, e.g. "
                    "dmc:cartpole-swingup) or 'gym:ENV_ID' (Gymnasium, e.g. gym:Pendulum-v1).")
    p.add_argument("plant", metavar="PLANT", help="cstr, dmc:DOMAIN-TASK or gym:ENV_ID")
    p.add_argument("--runs", type=positive_int, default=16, help="runs (episodes) in the campaign (default 16)")
    p.add_argument("--steps", type=positive_int, default=600, help="samples per run (default 600)")
    p.add_argument("--seed", type=nonneg_int, default=0,
                   help="campaign seed; run i depends on (seed, i) only (default 0)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default recordings/PLANT)")
    p.add_argument("--policy", default=None,
                   help=f"cstr: {', '.join(policies.KINDS + ('mixed',))} (default mixed: one per run); "
                        "dmc/gym: uniform, repeat, ou (default uniform)")
    p.add_argument("--workers", type=positive_int, default=1, help="worker processes (default 1)")
    p.add_argument("--shard", type=shard, default=(0, 1), metavar="i/n",
                   help="simulate only runs with index = i mod n, for cluster job arrays (default 0/1)")
    p.add_argument("--overwrite", action="store_true", help="replace recordings that already exist")
    p.add_argument("--resume", action="store_true",
                   help="complete an interrupted campaign: keep the runs of this campaign (same plant, seed, runs "
                        "and settings) already in --out, simulate the missing ones; a folder of another campaign "
                        "is refused")
    p.add_argument("--pixels", action="store_true", help="dmc: also record camera frames (needs EGL or OSMesa)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    r = p.add_argument_group("reactor only")
    r.add_argument("--fault", type=_fault, action="append", default=None, metavar="SPEC",
                   help="fault for every run: 'random', or KIND[:MAGNITUDE][@ONSET_MIN] with KIND one of "
                        f"{', '.join(faults.KINDS)}; repeatable (default none)")
    r.add_argument("--fault-probability", type=fraction, default=None,
                   help="share of runs faulted under 'random' (default 0.5)")
    r.add_argument("--sample-period-min", type=positive_float, default=None,
                   help="sample period, minutes (default 0.1)")
    r.add_argument("--manipulated", choices=("coolant_inlet", "coolant_flow"), default=None,
                   help="the coolant variable the policy moves (default coolant_inlet)")
    r.add_argument("--wavelengths", type=int, default=None, help="spectrometer channels, 64-256 (default 128)")
    r.add_argument("--no-disturbances", action="store_true", default=None, help="hold the feed at nominal")
    r.add_argument("--no-jacket", action="store_true", default=None,
                   help="ideal jacket: the classic two-state reactor")
    r.add_argument("--live", type=nonneg_float, default=None, metavar="SECONDS",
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
        raise _usage(str(exc)) from None


def _usage(message: str) -> UsageError:
    return usage_error("simulate", message)


def cmd_simulate(args) -> int:
    if args.resume and args.overwrite:
        raise _usage("--resume completes a campaign and --overwrite replaces it: choose one")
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
    bar = progress.bar(total=len(indices), desc=f"simulate {args.plant}", unit="run", quiet=args.quiet)
    try:
        summaries = campaign.run_campaign(cfg, args.out, args.runs, args.seed, workers=args.workers,
                                          shard=args.shard, overwrite=args.overwrite, progress=bar.update,
                                          pace_s=args.live, resume=args.resume)
    finally:
        bar.close()
    faulted = sum(bool(s["faults"]) for s in summaries)
    runaways = sum(s["runaway"] for s in summaries)
    print(f"wrote {len(summaries)} runs x {args.steps} steps to {args.out} in {time.perf_counter() - start:.1f} s "
          f"({faulted} with faults, {runaways} with a runaway above {cfg.safety_limit_K:g} K)"
          + _kept(args, len(indices) - len(summaries)))
    return 0


def _kept(args, kept: int) -> str:
    return f"; {kept} runs of the campaign were there already" if args.resume else ""


def _simulate_mujoco(args) -> int:
    reactor_flags = [f"--{n.replace('_', '-')}" for n in REACTOR_DEFAULTS if getattr(args, n) is not None]
    if reactor_flags:
        raise _usage(f"{', '.join(reactor_flags)} only apply to the reactor (cstr)")
    from plants.pool import shard_indices
    from plants.mujoco import plants as mujoco_plants  # a bare 'plants' would read as the package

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
    bar = progress.bar(total=len(indices), desc=f"simulate {args.plant}", unit="run", quiet=args.quiet)
    try:
        summaries = mujoco_plants.run_campaign(args.plant, args.out, args.runs, args.steps, args.seed, policy=policy,
                                               workers=args.workers, shard=args.shard, overwrite=args.overwrite,
                                               progress=bar.update, pixels=args.pixels, resume=args.resume)
    except ValueError as exc:  # run_campaign checks its arguments against the plant before writing anything
        raise _usage(str(exc)) from None
    finally:
        bar.close()
    steps = sum(s["steps"] for s in summaries)
    mean_return = sum(s["return"] for s in summaries) / max(1, len(summaries))
    print(f"wrote {len(summaries)} episodes ({steps} steps) to {args.out} in {time.perf_counter() - start:.1f} s "
          f"(mean return {mean_return:.3g})" + _kept(args, len(indices) - len(summaries)))
    return 0
