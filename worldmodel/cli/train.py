"""``worldmodel train``: the flags map onto :mod:`worldmodel.config` dataclasses, run by
:func:`worldmodel.training.trainer.train`."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from worldmodel import outputs, progress
from worldmodel.config import (ANCHOR_SKIP_FITS, DESIGNS, LR_SCHEDULES, MODEL_KINDS, OBS_LOSSES, PRECISIONS,
                               RECON_WEIGHTINGS, STOCHASTIC_KINDS, DataConfig, ModelConfig, RunConfig, TrainConfig)

from .args import (DEVICE_HELP, device, nonneg_float, nonneg_int, open_fraction, positive_float, positive_int,
                   usage_error)

# flag -> (config section, field); every one defaults to None so that --resume can tell what was given
_FLAGS = {
    "design": ("model", "design"), "open_loop": ("model", "open_loop"), "skip_fit": ("model", "anchor_skip_fit"),
    "model": ("model", "kind"), "stochastic": ("model", "stochastic"), "deter": ("model", "deter"),
    "hidden": ("model", "hidden"), "stoch": ("model", "stoch"), "classes": ("model", "classes"),
    "obs_loss": ("model", "obs_loss"), "kl_dyn": ("model", "kl_dyn"), "kl_rep": ("model", "kl_rep"),
    "free_nats": ("model", "free_nats"), "recon_weighting": ("model", "recon_weighting"),
    "decoder_action": ("model", "decoder_action"), "decoder_basis": ("model", "decoder_basis"),
    "decoder_symlog": ("model", "decoder_symlog"), "prior_recon": ("model", "prior_recon"),
    "obs": ("data", "obs"), "action": ("data", "action"), "validation_fraction": ("data", "validation_fraction"),
    "rate": ("data", "rate_hz"),
    "steps": ("train", "steps"), "batch": ("train", "batch"), "seq": ("train", "seq"), "lr": ("train", "lr"),
    "warmup": ("train", "warmup"), "lr_schedule": ("train", "lr_schedule"), "seed": ("train", "seed"),
    "validate_every": ("train", "validate_every"),
    "checkpoint_every": ("train", "checkpoint_every"), "checkpoint_minutes": ("train", "checkpoint_minutes"),
    "context": ("train", "context"), "device": ("train", "device"), "precision": ("train", "precision"),
}


_DREAMER_ONLY = ("obs_loss", "recon_weighting", "decoder_action", "decoder_basis", "decoder_symlog", "prior_recon")
_ANCHORED_ONLY = ("open_loop", "skip_fit")


def add_train(sub) -> None:
    p = sub.add_parser("train", help="train a world model on recordings",
                       description="Train a world model on MCAP recordings: by default the anchored RSSM (its "
                                   "forecast starts from the last measurement; trained on its own open-loop "
                                   "rollouts), or with --design dreamer DreamerV3's. Writes OUT/checkpoint.pt, "
                                   "OUT/metrics.jsonl and OUT/config.json. Runs under torchrun for data-parallel "
                                   "training.")
    p.add_argument("data", nargs="+", type=Path, help="recordings: .mcap files or folders")
    p.add_argument("--out", type=Path, required=True, help="run folder, e.g. runs/cstr")
    p.add_argument("--resume", action="store_true", help="continue OUT/checkpoint.pt (flags must not change it)")
    p.add_argument("--obs", nargs="+", default=None, metavar="TOPIC[.FIELD]",
                   help="observation channels, or field paths of any MCAP file such as a ROS 2 bag "
                        "(/joint_states.position; 'worldmodel info FILE' lists them) (default: the recordings' "
                        "observation_channels)")
    p.add_argument("--action", nargs="+", default=None, metavar="TOPIC[.FIELD]",
                   help="action channels or field paths (default: the recordings' action_channels)")
    p.add_argument("--rate", type=positive_float, default=None, metavar="HZ",
                   help="files read by field path: the sample clock their topics are aligned to (default: the "
                        "slowest observation topic's median rate); the checkpoint keeps it")
    p.add_argument("--steps", type=positive_int, default=None, help="optimiser steps (default 2000)")
    p.add_argument("--batch", type=positive_int, default=None, help="sequences per batch (default 16)")
    p.add_argument("--seq", type=positive_int, default=None, help="sequence length T (default 64)")
    p.add_argument("--lr", type=positive_float, default=None, help="peak learning rate (default 3e-4)")
    p.add_argument("--warmup", type=nonneg_int, default=None, help="warm-up steps (default 200)")
    p.add_argument("--lr-schedule", choices=LR_SCHEDULES, default=None,
                   help="after the warm-up: constant (default, as DreamerV3) or cosine (decays to 5%% of --lr by "
                        "the last step; finer reconstructions)")
    p.add_argument("--seed", type=nonneg_int, default=None, help="seed of weights and batches (default 0)")
    p.add_argument("--design", choices=DESIGNS, default=None,
                   help="anchored (default: the last observation enters the recurrence, a linear skip fitted "
                        "robustly, the forecast decoded as its correction, open-loop training) or dreamer (DreamerV3's "
                        "world model, the default of --model transformer and of non-categorical latents)")
    p.add_argument("--open-loop", type=nonneg_float, default=None, metavar="W",
                   help="anchored: weight of the open-loop imagination term (default 1; 0: none)")
    p.add_argument("--skip-fit", choices=ANCHOR_SKIP_FITS, default=None,
                   help="anchored: how the linear skip is fitted on the training runs: huber (default; runaway and "
                        "fault steps weigh less, so it fits normal operation) or least_squares")
    p.add_argument("--model", choices=MODEL_KINDS, default=None, help="latent dynamics (default rssm)")
    p.add_argument("--stochastic", choices=STOCHASTIC_KINDS, default=None,
                   help="stochastic state: categorical (default), gaussian, none")
    p.add_argument("--deter", type=positive_int, default=None, help="deterministic state size (default 256)")
    p.add_argument("--hidden", type=positive_int, default=None, help="hidden units (default 256)")
    p.add_argument("--stoch", type=positive_int, default=None, help="categorical variables (default 32)")
    p.add_argument("--classes", type=positive_int, default=None, help="classes per variable (default 32)")
    p.add_argument("--obs-loss", choices=OBS_LOSSES, default=None,
                   help="reconstruction loss (default symlog_mse)")
    p.add_argument("--recon-weighting", choices=RECON_WEIGHTINGS, default=None,
                   help="how the channels share the reconstruction loss: groups (default, every channel alike: a "
                        "spectrum does not drown the scalar readings) or dims (every dimension alike, DreamerV3)")
    p.add_argument("--decoder-action", action=argparse.BooleanOptionalAction, default=None,
                   help="decoders also read the previous action a_{t-1} (default on)")
    p.add_argument("--decoder-basis", type=nonneg_int, default=None, metavar="K",
                   help="decode channels of 32 or more columns (a spectrum) as K principal components of the "
                        "training split; 0: column by column (default 0)")
    p.add_argument("--decoder-symlog", action=argparse.BooleanOptionalAction, default=None,
                   help="decoders predict symlog of the normalised observation (default on; --no-decoder-symlog: "
                        "the normalised observation itself)")
    p.add_argument("--prior-recon", type=nonneg_float, default=None, metavar="W",
                   help="weight of the reconstruction from prior samples (overshooting at distance 1; default 3; 0: "
                        "DreamerV3)")
    p.add_argument("--kl-dyn", type=nonneg_float, default=None, help="dynamics KL weight (default 0.5)")
    p.add_argument("--kl-rep", type=nonneg_float, default=None, help="representation KL weight (default 0.1)")
    p.add_argument("--free-nats", type=nonneg_float, default=None, help="free bits per step (default 1.0)")
    p.add_argument("--validation-fraction", type=open_fraction, default=None,
                   help="share of the runs held out for validation, within (0, 1); at least one run (default 0.1)")
    p.add_argument("--context", type=positive_int, default=None, help="validation context steps (default 16)")
    p.add_argument("--validate-every", type=positive_int, default=None, help="steps between validations (250)")
    p.add_argument("--checkpoint-every", type=positive_int, default=None, help="steps between checkpoints (500)")
    p.add_argument("--checkpoint-minutes", type=positive_float, default=None,
                   help="also checkpoint after this many minutes (10)")
    p.add_argument("--device", type=device, default=None, help=DEVICE_HELP)
    p.add_argument("--precision", choices=PRECISIONS, default=None,
                   help="matmul operands: auto (default: bfloat16 for models 256 wide or more on CPUs with AMX, "
                        "else float32), float32, or bfloat16 (mixed precision)")
    p.add_argument("--no-cache", action="store_true", help="do not use or write the decoded-recording cache")
    p.add_argument("--logdir", type=Path, default=None,
                   help="where the TensorBoard event files go (default OUT; open with 'tensorboard --logdir OUT')")
    p.add_argument("--no-tensorboard", action="store_true", help="write no TensorBoard event files")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _config(args, base: RunConfig) -> RunConfig:
    sections = {"model": {}, "data": {}, "train": {}}
    for flag, (section, name) in _FLAGS.items():
        value = getattr(args, flag)
        if value is not None:
            sections[section][name] = tuple(value) if isinstance(value, list) else value
    model = sections["model"]
    if "design" not in model and ("kind" in model or "stochastic" in model):
        model["design"] = None  # the design these dynamics have (ModelConfig.design)
    design = model.get("design", base.model.design) or \
        ModelConfig(kind=model.get("kind", base.model.kind), stochastic=model.get("stochastic", "categorical")).design
    other = {"anchored": _DREAMER_ONLY, "dreamer": _ANCHORED_ONLY}[design]
    given = [f"--{flag.replace('_', '-')}" for flag in other if getattr(args, flag) is not None]
    if given:
        raise usage_error("train", f"{', '.join(given)} applies to --design "
                                   f"{'dreamer' if design == 'anchored' else 'anchored'} only")
    try:
        return RunConfig(model=dataclasses.replace(base.model, **sections["model"]),
                         data=dataclasses.replace(base.data, **sections["data"]),
                         train=dataclasses.replace(base.train, **sections["train"]))
    except ValueError as exc:
        raise usage_error("train", str(exc)) from None


def cmd_train(args) -> int:
    import os
    from contextlib import nullcontext

    from plants.lock import hold

    with hold(args.out) if os.environ.get("RANK", "0") == "0" else nullcontext():  # torchrun: rank 0 writes
        return _train(args)


def _train(args) -> int:
    from worldmodel.model.precision import resolve_precision
    from worldmodel import checkpoint
    from worldmodel.data.loader import load
    from worldmodel.training.trainer import check_out, train

    base = RunConfig(ModelConfig(), DataConfig(), TrainConfig())
    ckpt = args.out / checkpoint.FILENAME
    outputs.folder(args.out)  # before the recordings are read: a bad --out is one line at once
    check_out(args.out, args.resume)
    if args.resume:
        base = checkpoint.run_config(checkpoint.load(ckpt), ckpt)
    cfg = _config(args, base)
    bar = progress.bar(desc="read recordings", unit="file", quiet=args.quiet)
    data = load(args.data, cfg.data, cfg.train.seq, cache=not args.no_cache, progress=bar.update)
    bar.close()
    cfg = dataclasses.replace(cfg, data=data.config or cfg.data)  # the clock foreign files were read at
    for w in data.warnings:
        print(f"worldmodel train: warning: {w}", file=sys.stderr)
    print(f"training on {len(data.train)} runs ({sum(len(e) for e in data.train)} steps), validating on "
          f"{len(data.val)}; observations {data.spec.obs_size} ({', '.join(data.obs_topics)}), actions "
          f"{data.spec.action_size} ({', '.join(data.action_topics)}); matmul precision "
          f"{resolve_precision(cfg.train.precision, cfg.train.device, cfg.model)}")
    result = train(data, args.out, cfg, resume=args.resume, progress=not args.quiet, logdir=args.logdir,
                   tensorboard=not args.no_tensorboard)
    nmse = ", ".join(f"h{k[6:]} {v:.3f}" for k, v in result.items() if k.startswith("nmse_h"))
    print(f"done: {ckpt}; validation open-loop normalised MSE, mean of the readings, {nmse}")
    return 0
