"""The trainer: one visible loop. Sample a batch, compute the loss, step AdamW, log, validate, checkpoint.

Under ``torchrun --nproc_per_node=K`` the same loop runs with DistributedDataParallel (gloo on CPU, NCCL on CUDA):
every rank draws its own sequences, gradients are averaged, rank 0 writes metrics and checkpoints.

Outputs in the run folder: ``checkpoint.pt`` (latest; atomically replaced), ``metrics.jsonl`` (one JSON object per
logged step or validation, appended line by line), ``config.json`` (the full configuration, for reading without
torch). A full disk is ``outputs.NoSpaceError`` naming the file; the earlier checkpoint stays.

Ctrl-C (SIGINT) writes a checkpoint of the last whole step: one that arrives within a step (from drawing its batch
to counting it) is held until the step ends (:class:`_Interrupts`), so the model, optimiser, schedule, sampler and
RNG state saved agree with the step saved, and ``--resume`` ends where an uninterrupted run would.
"""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from pathlib import Path

import torch
import torch.distributed as dist

from plants.files import write_json, write_text_atomic
from plants.provenance import versions
from worldmodel import checkpoint
from worldmodel.config import RunConfig, TrainConfig, to_dict
from worldmodel.device import require_device
from worldmodel.data.loader import Dataset, SequenceSampler
from worldmodel.data.readings import short_name
from worldmodel.errors import TrainError  # noqa: F401 - raised here, importable from here
from worldmodel.evaluation.openloop import horizon_readings
from worldmodel.model.loss import world_model_loss
from worldmodel.model.designs import make_model, prepare
from worldmodel.model.world_model import WorldModel
from worldmodel.outputs import append, writing
from worldmodel.progress import bar as progress_bar  # 'bar' and 'progress' are local names here

from .allocator import keep_freed_memory

"""Packages whose versions a run folder's config.json and checkpoints record."""
METRICS = "metrics.jsonl"
SIGINT_AT_STEP = "WORLDMODEL_TEST_SIGINT_AT_STEP"
"""For tests of Ctrl-C: with this set to k, the trainer sends itself SIGINT right after drawing the batch of step
k (1-based), the moment an interrupt is most likely to leave a step half done."""


def _distributed(device: str) -> tuple[int, int, str]:
    """(rank, world size, this rank's device). torchrun sets WORLD_SIZE, RANK, LOCAL_RANK and the rendezvous."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, device
    cuda = device.startswith("cuda")
    if cuda:
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if cuda else "gloo")
    return dist.get_rank(), world, device


def build_model(cfg: RunConfig, data: Dataset, device: str):
    """An untrained model of ``cfg.model.design``, set up from the training split (normalisation, bases, the
    anchored design's linear skip)."""
    torch.manual_seed(cfg.train.seed)
    model = make_model(cfg.model, data.spec).set_precision(cfg.train.precision, device)
    model.set_normalisation(data.obs_mean, data.obs_std, data.act_mean, data.act_std)
    prepare(model, [(ep.obs, ep.action) for ep in data.train])
    return model.to(device)


def make_optimizer(model: torch.nn.Module, lr: float, weight_decay: float = 0.0) -> torch.optim.Optimizer:
    """AdamW; the fused kernel where torch has one for the device (faster than the per-tensor loop)."""
    try:
        return torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay, eps=1e-6, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay, eps=1e-6)


def lr_factor(step: int, cfg: TrainConfig) -> float:
    """Learning rate of optimiser step ``step`` (0-based) as a fraction of cfg.lr: linear warm-up over
    cfg.warmup steps, then constant or half a cosine down to cfg.lr_final_fraction at step cfg.steps - 1."""
    warm = max(1, cfg.warmup)
    if step < warm or cfg.lr_schedule == "constant":
        return min(1.0, (step + 1) / warm)
    progress = min(1.0, (step - warm + 1) / max(1, cfg.steps - warm))
    return cfg.lr_final_fraction + (1.0 - cfg.lr_final_fraction) * 0.5 * (1.0 + math.cos(math.pi * progress))


def check_out(out: str | os.PathLike, resume: bool) -> None:
    """Refuse a run folder that training would mix with another run's files, before any work: without ``resume``
    one that holds a checkpoint, or the ``metrics.jsonl`` of a run that stopped before its first checkpoint (which
    a new run would append to); with it, one without a checkpoint."""
    out = Path(out)
    ckpt, metrics = out / checkpoint.FILENAME, out / METRICS
    if out.exists() and not out.is_dir():
        raise TrainError(f"--out {out} exists and is not a folder")
    if resume and not ckpt.is_file():
        raise checkpoint.CheckpointError(f"{ckpt}: no such checkpoint")
    if not resume and ckpt.exists():
        raise TrainError(f"{ckpt} exists: pass --resume to continue it, or choose another --out")
    if not resume and metrics.exists():
        raise TrainError(f"{metrics} exists but {ckpt} does not (a run that stopped before its first checkpoint): "
                         f"remove {metrics} to train afresh there, or choose another --out")


def train(data: Dataset, out: str | os.PathLike, cfg: RunConfig, resume: bool = False, progress: bool = True,
          log=print, stop_after: int | None = None, logdir: str | os.PathLike | None = None,
          tensorboard: bool = True) -> dict:
    """Train on ``data`` into the folder ``out``; returns the last validation figures.

    resume: continue from out/checkpoint.pt (its configuration must equal ``cfg``); without it, ``out`` must hold
    no other run's checkpoint or metrics (:func:`check_out`). stop_after: end after this many optimiser steps of
    this call, with a checkpoint (for tests of interrupted runs). tensorboard: write TensorBoard curves into
    ``logdir`` (default ``out``; :mod:`.tensorboard`).
    """
    out = Path(out)
    check_out(out, resume)
    keep_freed_memory()
    require_device(cfg.train.device, TrainError)
    rank, world, device = _distributed(cfg.train.device)
    model = build_model(cfg, data, device)
    opt = make_optimizer(model, cfg.train.lr, cfg.train.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, cfg.train))
    sampler = SequenceSampler(data.train, cfg.train.seq, cfg.train.batch, cfg.train.seed, rank)
    step = 0
    ckpt_path = out / checkpoint.FILENAME
    if resume:
        state = checkpoint.load(ckpt_path)
        saved = checkpoint.run_config(state, ckpt_path)
        if saved != cfg:
            diff = _config_diff(to_dict(saved), to_dict(cfg))
            raise TrainError(f"--resume with a changed configuration ({diff}); use a new --out or the same flags")
        if state["data"] != data.describe():
            raise TrainError(f"{ckpt_path}: the data's channels differ from the checkpoint's")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        sampler.load_state_dict(state["sampler"][rank] if rank < len(state["sampler"]) else state["sampler"][0])
        torch.set_rng_state(state["torch_rng"])
        step = int(state["step"])
        if rank == 0:
            _trim_metrics(out / METRICS, step)
    net = _Loss(model)
    if world > 1:  # gradients are averaged across ranks during backward
        net = torch.nn.parallel.DistributedDataParallel(net)
    curves = None
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        if tensorboard:
            from .tensorboard import Curves

            curves = Curves(out if logdir is None else logdir, start_step=step)
        with writing(out / "config.json"):
            write_json(out / "config.json", {"config": to_dict(cfg), "data": data.describe(),
                                              "versions": versions(*checkpoint.VERSIONS), "matmul_precision": model.precision})

    def save() -> None:
        samplers = [sampler.state_dict()]
        if world > 1:
            gathered = [None] * world
            dist.all_gather_object(gathered, sampler.state_dict())
            samplers = gathered
        if rank == 0:
            checkpoint.save(ckpt_path, {
                "model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                "sampler": samplers, "torch_rng": torch.get_rng_state(), "step": step, "config": to_dict(cfg),
                "data": data.describe(), "versions": versions(*checkpoint.VERSIONS), "matmul_precision": model.precision,
                "normalisation": {k: getattr(data, k).tolist() for k in ("obs_mean", "obs_std", "act_mean",
                                                                          "act_std")}})

    bar = progress_bar(total=cfg.train.steps, desc="train", unit="step", quiet=not progress or rank != 0,
                       initial=step, delay=0)
    last_ckpt, wait, busy, done_here = time.monotonic(), 0.0, 0.0, 0
    last_log = (time.monotonic(), step)
    result: dict = {}
    sigint_at = int(os.environ.get(SIGINT_AT_STEP, "0"))
    interrupts = _Interrupts().install()
    try:
        while step < cfg.train.steps:
            interrupts.step_begins()
            t0 = time.perf_counter()
            batch = {k: torch.as_tensor(v, device=device) for k, v in sampler.sample().items()}
            if step + 1 == sigint_at:
                os.kill(os.getpid(), signal.SIGINT)
            t1 = time.perf_counter()
            model.train()
            loss, metrics = net(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip))
            if not math.isfinite(loss.item()):
                raise TrainError(f"the loss became {loss.item()} at step {step}; lower --lr")
            opt.step()
            sched.step()
            step += 1
            done_here += 1
            wait, busy = wait + (t1 - t0), busy + (time.perf_counter() - t0)
            bar.update(1)
            bar.set_postfix(loss=f"{metrics['loss']:.3f}", recon=f"{_recon(metrics):.3f}",
                            kl=f"{metrics['kl']:.2f}", refresh=False)
            if rank == 0 and (step % 10 == 0 or step == 1):
                now = time.monotonic()
                record = {"step": step, **metrics, "grad_norm": grad_norm, "lr": sched.get_last_lr()[0],
                          "data_wait_fraction": wait / busy,
                          "steps_per_s": (step - last_log[1]) / max(now - last_log[0], 1e-9)}
                last_log = (now, step)
                _append(out / METRICS, record)
                if curves is not None:
                    curves.train(step, record)
            interrupts.step_ends()  # a Ctrl-C held during the step is raised here
            if step % cfg.train.validate_every == 0 or step == cfg.train.steps:
                result = validate(model, data, cfg, step)
                result["data_wait_fraction"] = wait / busy
                if rank == 0:
                    _append(out / METRICS, result)
                    if curves is not None:
                        curves.validation(result)
                    log(_format_validation(result))
            minutes = (time.monotonic() - last_ckpt) / 60
            if step % cfg.train.checkpoint_every == 0 or step == cfg.train.steps or \
                    minutes >= cfg.train.checkpoint_minutes:
                save()
                last_ckpt = time.monotonic()
            if stop_after is not None and done_here >= stop_after:
                save()
                break
    except KeyboardInterrupt:
        bar.close()
        if not interrupts.torn:  # else the state is half a step: the last checkpoint stays
            save()
        raise
    finally:
        interrupts.restore()
        if curves is not None:
            curves.close()
    bar.close()
    if world > 1:
        result["replica_max_abs_diff"] = _replica_spread(model)
        if rank == 0:
            _append(out / "metrics.jsonl", {"step": step, "replica_max_abs_diff": result["replica_max_abs_diff"]})
    return result


def _replica_spread(model: WorldModel) -> float:
    """Largest difference of any parameter between ranks (0.0 when DDP kept the replicas identical)."""
    flat = torch.cat([p.detach().flatten() for p in model.parameters()])
    gathered = [torch.empty_like(flat) for _ in range(dist.get_world_size())]
    dist.all_gather(gathered, flat)
    return max(float((g - gathered[0]).abs().max()) for g in gathered)


class _Interrupts:
    """SIGINT (Ctrl-C) during training, from ``install`` to ``restore``. Between ``step_begins`` and ``step_ends``
    the first one is held and raised as KeyboardInterrupt at ``step_ends``, so that what is saved on interrupt is
    a whole step; a second one there is raised at once (``torn``: the state is half a step, not to be saved).
    Elsewhere (validation, checkpoints) it is raised at once, as Python does. Only in the main thread, and only
    where SIGINT has Python's default handler (an ignored SIGINT stays ignored)."""

    def __init__(self):
        self.in_step = self.pending = self.torn = False
        self._old = None

    def install(self) -> "_Interrupts":
        if threading.current_thread() is threading.main_thread() and \
                signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            self._old = signal.signal(signal.SIGINT, self._handle)
        return self

    def restore(self) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
            self._old = None

    def _handle(self, signum, frame) -> None:
        if self.in_step and not self.pending:
            self.pending = True
            return
        self.torn = self.in_step
        raise KeyboardInterrupt

    def step_begins(self) -> None:
        self.in_step = True

    def step_ends(self) -> None:
        self.in_step = False
        if self.pending:
            self.pending = False
            raise KeyboardInterrupt


class _Loss(torch.nn.Module):
    """The loss as a module, so that DistributedDataParallel sees the forward pass it has to synchronise."""

    def __init__(self, model: WorldModel):
        super().__init__()
        self.model = model

    def forward(self, batch):
        return world_model_loss(self.model, batch)


def validate(model: WorldModel, data: Dataset, cfg: RunConfig, step: int) -> dict:
    """Validation loss on held-out runs and open-loop normalised MSE at the configured horizons."""
    model.eval()
    with torch.random.fork_rng(devices=[]), torch.no_grad():
        torch.manual_seed(cfg.train.seed + 7919)
        val_sampler = SequenceSampler(data.val, cfg.train.seq, cfg.train.batch, cfg.train.seed + 1)
        device = next(model.parameters()).device
        batch = {k: torch.as_tensor(v, device=device) for k, v in val_sampler.sample().items()}
        _, metrics = world_model_loss(model, batch)
        longest = max(len(ep) for ep in data.val)
        context = min(cfg.train.context, max(1, longest - max(cfg.train.horizons)))
        horizons = [h for h in cfg.train.horizons if context + h <= longest]
        scores = horizon_readings(model, data.val, context, horizons, data.obs_std, data.readings,
                                  device, samples=cfg.train.validation_samples) if horizons else {}
    model.train()
    out = {"step": step, "validation": True, "val_loss": metrics["loss"], "val_recon": _recon(metrics),
           "val_kl": metrics["kl"], "context": context}
    if scores:
        out.update({f"nmse_h{h}": v for h, v in scores.pop("readings").items()})
        out.update({f"nmse_dims_h{h}": v for h, v in scores.pop("dims").items()})
        out["readings"] = {name: {str(h): v for h, v in by_h.items()} for name, by_h in scores.items()}
    return out



def _recon(metrics: dict) -> float:
    """The reconstruction error: the dreamer design's loss terms, the anchored design's plain mean squared error
    (its loss terms are scale-free)."""
    if "mse/recon" in metrics:
        return metrics["mse/recon"]
    return sum(v for k, v in metrics.items() if k.startswith("recon/"))


def _format_validation(r: dict) -> str:
    nmse = "  ".join(f"h{k[6:]} {v:.3f}" for k, v in r.items() if k.startswith("nmse_h"))
    text = (f"step {r['step']}: val loss {r['val_loss']:.3f} (recon {r['val_recon']:.3f}, kl {r['val_kl']:.2f}); "
            f"open-loop normalised MSE after {r['context']} context steps, mean of readings: {nmse}")
    if r.get("readings"):
        names = list(r["readings"])
        per = "  ".join(f"{short_name(n, names)} " + "/".join(f"{v:.3f}" for v in by_h.values())
                        for n, by_h in r["readings"].items())
        text += f"; per reading at h{'/'.join(next(iter(r['readings'].values())))}: {per}"
    return text + f"; data wait {100 * r.get('data_wait_fraction', 0):.1f} % of step time"


def _config_diff(a: dict, b: dict, prefix: str = "") -> str:
    """The first setting that differs, as 'section.name was X, now Y' ('' if none)."""
    for key in a:
        if isinstance(a[key], dict):
            d = _config_diff(a[key], b.get(key, {}), f"{prefix}{key}.")
            if d:
                return d
        elif a[key] != b.get(key):
            return f"{prefix}{key} was {a[key]!r}, now {b.get(key)!r}"
    return ""


def _trim_metrics(path: Path, step: int) -> None:
    """Before a resume from ``step``: drop the lines a killed run logged after its last checkpoint, which the
    resumed run logs again (atomically; a missing log stays missing)."""
    if not path.is_file():
        return
    lines = path.read_text().splitlines(keepends=True)
    def logged_by_then(line: str) -> bool:
        try:  # a line cut short by kill -9 goes too
            return line.endswith("\n") and json.loads(line).get("step", 0) <= step
        except ValueError:
            return False

    kept = [line for line in lines if logged_by_then(line)]
    if len(kept) != len(lines):
        with writing(path):
            write_text_atomic(path, "".join(kept))


def _append(path: Path, record: dict) -> None:
    append(path, json.dumps(record) + "\n")
