"""``worldmodel rollout`` and ``worldmodel whatif``: a trained model's forecasts and counterfactuals as Rerun files.

The computation is worldmodel/rerun/rollout.py (and whatif.py), the file worldmodel/rerun/writer.py, the layout
docs/rerun-layout.md.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

from plants.provenance import versions
from worldmodel import outputs, progress

from .args import DEVICE_HELP, UsageError, device, nonneg_int, positive_float, positive_int, usage_error

ACTION_SPECS = ("recorded: the recorded actions; hold: the action at the fork step held; const:V: V held; "
                "step:D[@K]: the action at the fork step, plus D from imagined step K on (default 0); offset:D: the "
                "recorded actions plus D; ramp:D: the action at the fork step plus D per step. V and D are in the "
                "action's units, one value for every action dimension or one per dimension, comma-separated "
                "(const:295, step:+5@3, offset:-2,0.1).")
"""The --actions grammar (worldmodel.rerun.whatif.parse_actions)."""
VERSIONS = ("worldmodel", "torch", "numpy", "rerun-sdk", "python")
"""Packages whose versions a recording's properties name."""


def _common(p, what: str) -> None:
    p.add_argument("checkpoint", type=Path, help="checkpoint.pt, or the run folder that holds it")
    p.add_argument("--out", type=Path, required=True, help=f"the {what} to write, e.g. recordings/NAME.rrd")
    p.add_argument("--horizon", type=positive_int, default=20, help="imagined steps H (default 20)")
    p.add_argument("--samples", type=positive_int, default=16, help="imagined trajectories K (default 16)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of the imagined samples (default 0)")
    p.add_argument("--device", type=device, default="cpu", help=DEVICE_HELP)
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def add_rollout(sub) -> None:
    p = sub.add_parser(
        "rollout", help="real vs imagined runs, surprise (KL) and 3D poses, as a Rerun recording",
        description="Filter runs with a trained model and write a Rerun recording (.rrd): every sensor channel real "
                    "vs imagined, forecasts re-anchored every --every steps (observe up to t, imagine t .. t+H, K "
                    "samples as median, quantile band and mean +- std), KL(posterior || prior) per step with its "
                    "per-variable heat map and the alarm threshold, ground-truth fault and runaway intervals, the "
                    "spectrum as images (real, reconstructed) and, for dm_control plants, the bodies in 3D (imagined "
                    "ones as ghosts when the model was trained with --obs /obs /physics). Open with 'rerun OUT'. "
                    "Threshold: --threshold, else the checkpoint's monitor threshold, else the 99th percentile of "
                    "KL on the validation runs. Layout: docs/rerun-layout.md.")
    _common(p, "recording")
    p.add_argument("data", nargs="+", type=Path, help="recordings (.mcap files or folders); the validation runs "
                                                      "are the ones training held out of the same data")
    p.add_argument("--runs", nargs="+", default=None, metavar="RUN",
                   help="runs to draw: indices into DATA's recordings (sorted by path) or names (run-00003); "
                        "default the first validation run")
    p.add_argument("--context", type=positive_int, default=None,
                   help="steps observed before the first forecast (default: the checkpoint's validation context)")
    p.add_argument("--every", type=positive_int, default=10,
                   help="re-anchor a forecast every this many steps, at most --horizon (default 10)")
    p.add_argument("--threshold", type=positive_float, default=None, help="KL alarm threshold, nats")


def add_whatif(sub) -> None:
    p = sub.add_parser(
        "whatif", help="imagine alternative action sequences from one step of a run, as a Rerun recording",
        description="Observe RUN up to step --at, then imagine --horizon steps under each --actions SPEC (K "
                    "samples, the same random numbers for every SPEC) and write them beside what actually happened "
                    "to a Rerun recording. SPEC grammar: " + ACTION_SPECS)
    _common(p, "recording")
    p.add_argument("run", type=Path, help="one recording (.mcap)")
    p.add_argument("--at", type=nonneg_int, required=True, help="the fork step: observed up to and including it")
    p.add_argument("--actions", action="append", default=None, metavar="SPEC",
                   help="an action sequence (repeatable; default: recorded and hold)")
    p.add_argument("--before", type=nonneg_int, default=100, help="recorded steps shown before --at (default 100)")


def _usage(cmd: str, message: str) -> UsageError:
    return usage_error(cmd, message)


def _check_out(cmd: str, args) -> None:
    """Before any work: --out names an .rrd file that can be written (its folder made) and, without --overwrite,
    does not exist."""
    if args.out.suffix != ".rrd":
        raise _usage(cmd, f"--out must name an .rrd file, got {args.out}")
    outputs.file(args.out)
    if args.out.exists() and not args.overwrite:
        raise FileExistsError(f"{args.out} already exists; pass --overwrite to replace it")


def _load(path: Path, device: str):
    from worldmodel import checkpoint
    from worldmodel.checkpoint import load_model

    path = checkpoint.resolve(path)
    model, state = load_model(path, device)
    return path, model, state


def _select(tokens, files: list[Path], validation: list[str] | None, cmd: str) -> list[Path]:
    if tokens is None:
        if validation:
            return [Path(validation[0])]
        return files[:1]
    out = []
    for tok in tokens:
        if tok.isdigit():
            if int(tok) >= len(files):
                raise _usage(cmd, f"--runs {tok}: DATA holds {len(files)} recordings (indices 0-{len(files) - 1})")
            out.append(files[int(tok)])
            continue
        match = [f for f in files if tok in (f.stem, f.name, str(f))]
        if not match:
            raise _usage(cmd, f"--runs {tok}: no such run in DATA (it has {', '.join(f.stem for f in files[:5])}"
                              + (", ..." if len(files) > 5 else "") + ")")
        out.append(match[0])
    return out


def _config(args, context: int):
    from worldmodel.rerun.rollout import RolloutConfig

    try:
        return RolloutConfig(context=context, every=args.every, horizon=args.horizon, samples=args.samples,
                             seed=args.seed)
    except ValueError as exc:
        raise _usage("rollout", str(exc)) from None


def cmd_rollout(args) -> int:
    from plants.lock import hold

    with hold(args.out, one_file=True):
        return _rollout(args)


def _rollout(args) -> int:
    from plants.recording import find

    from worldmodel.rerun import rollout, writer
    from worldmodel import checkpoint
    from worldmodel.data.loader import read_run

    _check_out("rollout", args)
    start = time.perf_counter()
    _config(args, args.context or 1)  # usage errors before the model loads
    ckpt, model, state = _load(args.checkpoint, args.device)
    cfg = _config(args, args.context or checkpoint.run_config(state, ckpt).train.context)
    files = find(args.data)
    validation, threshold, source = rollout.validation_threshold(
        model, state, ckpt, args.data, files, args.threshold, "--threshold", names=args.runs is None)
    data_cfg = checkpoint.run_config(state, ckpt).data  # read as training read them (field paths, clock)
    recs = [r for p in _select(args.runs, files, validation, "rollout") for r in read_run(p, data_cfg)]
    _warn("rollout", recs)
    bar = progress.bar(total=0, desc="rollout", unit="forecast", quiet=args.quiet)
    results, notes = rollout.run_rollouts(model, state["data"], recs, cfg, threshold, source, progress=bar)
    bar.close()
    threshold, source = results[0].threshold, results[0].threshold_source
    props = {"command": "rollout", "checkpoint": str(ckpt), "checkpoint_step": int(state.get("step", -1)),
             "runs": [r.name for r in results], "config": dataclasses.asdict(cfg), "threshold_nats": threshold,
             "threshold_source": source, "seed": cfg.seed, "versions": versions(*VERSIONS)}
    writer.write_rollouts(args.out, results, props, cfg)
    for n in notes:
        print(f"worldmodel rollout: note: {n}", file=sys.stderr)
    steps = sum(len(r.t_ns) for r in results)
    forecasts = sum(len(r.forecast.anchors) for r in results)
    print(f"wrote {args.out}: {len(results)} run(s) ({', '.join(Path(r.name).stem for r in results)}; {steps} "
          f"steps, {forecasts} forecasts x {cfg.samples} samples, horizon {cfg.horizon}), KL "
          f"threshold {threshold:.4g} nats ({source}) in {time.perf_counter() - start:.1f} s; open it with "
          f"'rerun {args.out}'")
    return 0


def _warn(command: str, recs) -> None:
    """A line on stderr for each warning of the runs read (a truncated file, a damaged span left out), once."""
    for w in dict.fromkeys(w for r in recs for w in r.warnings):
        print(f"worldmodel {command}: warning: {w}", file=sys.stderr)


def cmd_whatif(args) -> int:
    from plants.lock import hold

    with hold(args.out, one_file=True):
        return _whatif(args)


def _whatif(args) -> int:
    from worldmodel.rerun import rollout, whatif, writer
    from worldmodel import checkpoint
    from worldmodel.data.loader import read_run

    _check_out("whatif", args)
    specs = args.actions or ["recorded", "hold"]
    ckpt, model, state = _load(args.checkpoint, args.device)
    recs = read_run(args.run, checkpoint.run_config(state, ckpt).data)
    if len(recs) > 1:
        raise _usage("whatif", f"{args.run} has {len(recs)} segments at the model's clock; name one as "
                               f"{recs[1].path}")
    rec = recs[0]
    _warn("whatif", recs)
    obs, act = rollout.run_arrays(rec, state["data"])
    if args.at > len(obs) - 1:
        raise _usage("whatif", f"--at {args.at} is past the run's last step {len(obs) - 1}")
    for s in specs:
        try:
            whatif.parse_actions(s, act, args.at, args.horizon)
        except ValueError as exc:
            raise _usage("whatif", str(exc)) from None
    cfg = rollout.RolloutConfig(context=1, every=1, horizon=args.horizon, samples=args.samples, seed=args.seed)
    w = whatif.whatif(model, obs, act, args.at, specs, cfg, name=rec.path)
    t_ns = rec.channel(state["data"]["obs_topics"][0]).t_ns[:len(obs)]
    props = {"command": "whatif", "checkpoint": str(ckpt), "run": rec.path, "at": args.at, "actions": specs,
             "horizon": cfg.horizon, "samples": cfg.samples, "seed": cfg.seed, "versions": versions(*VERSIONS)}
    writer.write_whatif(args.out, w, obs, act, t_ns, state["data"]["columns"], args.before, props, cfg.quantiles,
                        sample_period_s=rec.sample_period_s)
    print(f"wrote {args.out}: {len(specs)} action sequences ({', '.join(specs)}) from step {args.at} of "
          f"{Path(rec.path).stem}, horizon {cfg.horizon}, {cfg.samples} samples; open it with 'rerun {args.out}'")
    return 0
