#!/usr/bin/env python
"""Training step in float32 and in bfloat16 matmul operands, by model width: where 'auto' switches to bfloat16.

A reactor-sized batch (16 x 64 steps, 133 observations: five scalars and a 128-wavelength spectrum, one action);
widths 32 (4 x 4 categorical), 128 (16 x 16) and 256 (32 x 32, the standard size). Prints the median step time
of each and the bfloat16 / float32 ratio; model.AUTO_BFLOAT16_WIDTH is the width from which 'auto' picks bfloat16.

    python benchmarks/bench_precision.py [--repeats 20] [--results [FILE]]
    (--results: the table into docs/results.md, section precision-speed)
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from worldmodel.training.allocator import keep_freed_memory
from worldmodel.config import ModelConfig
from worldmodel.model.loss import world_model_loss
from worldmodel.model.precision import AUTO_BFLOAT16_WIDTH, resolve_precision
from worldmodel.model.world_model import DataSpec, WorldModel
from worldmodel.training.trainer import make_optimizer

SIZES = {32: dict(stoch=4, classes=4), 128: dict(stoch=16, classes=16), 256: dict(stoch=32, classes=32)}


def step_ms(width: int, precision: str, repeats: int) -> float:
    torch.manual_seed(0)
    cfg = ModelConfig(deter=width, hidden=width, embed=width, encoder_units=width, decoder_units=width,
                      **SIZES[width])
    model = WorldModel(cfg, DataSpec((("sensors", 5), ("spectrum", 128)), 1)).set_precision(precision)
    opt = make_optimizer(model, lr=1e-4)
    B, T = 16, 64
    batch = {"obs": torch.randn(B, T, 133), "action": torch.randn(B, T, 1),
             "is_first": torch.zeros(B, T, dtype=torch.bool)}
    times = []
    for i in range(5 + repeats):
        t0 = time.perf_counter()
        loss, _ = world_model_loss(model, batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if i >= 5:
            times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    from worldmodel import results

    results.add_flag(ap)
    args = ap.parse_args()
    keep_freed_memory()
    intro = (f"torch {torch.__version__}, {torch.get_num_threads()} threads; auto picks bfloat16 from width "
             f"{AUTO_BFLOAT16_WIDTH} where the CPU has AMX (here: {resolve_precision('auto')} at 256)")
    print(intro)
    rows = []
    for width in SIZES:
        f32, bf16 = (step_ms(width, p, args.repeats) for p in ("float32", "bfloat16"))
        print(f"width {width:>3}: float32 {f32:6.1f} ms, bfloat16 {bf16:6.1f} ms, ratio {bf16 / f32:.2f}")
        rows.append([width, f"{f32:.1f} ms", f"{bf16:.1f} ms", f"{bf16 / f32:.2f}"])
    if args.results:
        body = (f"{intro}; medians of {args.repeats} steps, batch 16 x 64, 133 observations.\n\n"
                + results.table(["width", "float32", "bfloat16", "bfloat16 / float32"], rows))
        print(f"wrote section precision-speed of {results.write_section('precision-speed', body, args.results)}")


if __name__ == "__main__":
    main()
