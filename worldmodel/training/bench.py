"""The world model's standard work, timed: what ``worldmodel bench`` and benchmarks/bench_worldmodel.py print.

Standard work: obs 8, action 2, deter 256, hidden 256, 32 x 32 categorical, MLP decoder 2 x 256. One training
step = forward, backward and AdamW step on a batch of 16 sequences x 50 steps (the anchored design: its filter
and its open-loop branch, fitted first to random runs). Imagination = 1000 trajectories x 50 steps from
posterior states, decoded to observations.
"""

from __future__ import annotations

import statistics
import time

import torch

from worldmodel import __version__
from worldmodel.config import ModelConfig
from worldmodel.model.loss import world_model_loss
from worldmodel.model.designs import make_model, prepare
from worldmodel.model.world_model import DataSpec
from worldmodel.results import cpu_model

from .allocator import keep_freed_memory
from .trainer import make_optimizer


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def standard_work(repeats: int = 20, device: str = "cpu", warmup: int = 5, precision: str = "auto",
                  design: str = "anchored") -> dict:
    """Medians of ``repeats`` timed training steps and imaginations (after ``warmup``), of the model of ``design``
    with matmul operands of type ``precision`` (see ``WorldModel.set_precision``; 'auto' is reported as the one
    it chose)."""
    keep_freed_memory()
    torch.manual_seed(0)
    model = make_model(ModelConfig(design=design), DataSpec((("obs", 8),), 2)).set_precision(precision, device)
    g = torch.Generator().manual_seed(1)
    prepare(model, [(torch.randn(200, 8, generator=g).numpy(), torch.randn(200, 2, generator=g).numpy())
                    for _ in range(4)])
    model = model.to(device)
    opt = make_optimizer(model, lr=1e-4)
    B, T = 16, 50
    batch = {"obs": torch.randn(B, T, 8, device=device), "action": torch.randn(B, T, 2, device=device),
             "is_first": torch.zeros(B, T, dtype=torch.bool, device=device)}
    batch["is_first"][:, 0] = True
    steps = []
    for i in range(warmup + repeats):
        _sync(device)
        t0 = time.perf_counter()
        loss, _ = world_model_loss(model, batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 100.0)
        opt.step()
        _sync(device)
        if i >= warmup:
            steps.append(time.perf_counter() - t0)
    model.eval()
    N, H = 1000, 50
    with torch.no_grad():
        ctx = model.observe(torch.randn(N, 5, 8, device=device), torch.randn(N, 5, 2, device=device),
                            torch.zeros(N, 5, dtype=torch.bool, device=device))
        start = ctx["state"]
        actions = torch.randn(N, H, 2, device=device)
        imag = []
        for i in range(1 + max(1, repeats // 2)):
            _sync(device)
            t0 = time.perf_counter()
            out = model.imagine(start, actions)
            _sync(device)
            if i >= 1:
                imag.append(time.perf_counter() - t0)
    assert out["obs"].shape == (1, N, H, 8)
    return {
        "train_step_ms": round(1e3 * statistics.median(steps), 2),
        "imagine_s": round(statistics.median(imag), 4),
        "train_step_ms_all": [round(1e3 * s, 2) for s in steps],
        "imagine_s_all": [round(s, 4) for s in imag],
        "design": model.design, "precision": model.precision, "device": device, "threads": torch.get_num_threads(), "torch": torch.__version__,
        "cpu": cpu_model(), "worldmodel": __version__,
        "parameters": sum(p.numel() for p in model.parameters()),
    }
