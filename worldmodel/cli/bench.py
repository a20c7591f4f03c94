"""``worldmodel bench``: time the world model's standard work (:func:`worldmodel.training.bench.standard_work`)."""

from __future__ import annotations

import json

from worldmodel.config import DESIGNS, PRECISIONS

from .args import DEVICE_HELP, device, positive_int


def add_bench(sub) -> None:
    p = sub.add_parser("bench", help="time the world model's standard work (training step, imagination)",
                       description="Standard work: obs 8, action 2, deter 256, hidden 256, 32 x 32 categorical, "
                                   "MLP decoder 2 x 256; a training step on batch 16 x 50 steps, and imagination "
                                   "of 1000 trajectories x 50 steps with decoding. Medians of --repeats.")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--design", choices=DESIGNS, default="anchored",
                   help="the world model timed (default anchored, the default of 'train'; dreamer: DreamerV3's)")
    p.add_argument("--repeats", type=positive_int, default=20,
                   help="timed training steps, after 5 untimed (default 20; half as many imaginations)")
    p.add_argument("--device", type=device, default="cpu", help=DEVICE_HELP)
    p.add_argument("--precision", choices=PRECISIONS, default="auto",
                   help="matmul operands, as 'train --precision' (default auto: bfloat16 on CPUs with AMX, else "
                        "float32, for this 256-wide model; the anchored design computes in float32)")


def cmd_bench(args) -> int:
    from worldmodel.training.bench import standard_work

    figures = standard_work(repeats=args.repeats, device=args.device, precision=args.precision, design=args.design)
    if args.json:
        print(json.dumps(figures))
    else:
        for key, value in figures.items():
            print(f"{key:<22} {value}")
    return 0
