#!/usr/bin/env python
"""The two designs' speed, alternating in one process: the anchored design's training step and imagination of the
standard work (``worldmodel bench``) against the dreamer design's, round after round, so that both meet the same
machine; the ratio per round and its median (issue 26's target: at most 1.5x).

    python benchmarks/bench_designs.py [--rounds 3] [--repeats 10] [--results [FILE]]
    (--results: the table into docs/results.md, section worldmodel-designs-speed)
"""

from __future__ import annotations

import argparse
import statistics

from worldmodel import results
from worldmodel.training.bench import standard_work

KEYS, TARGET = ("train_step_ms", "imagine_s"), 1.5


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3, help="alternations of the two designs (default 3)")
    ap.add_argument("--repeats", type=int, default=10, help="timed steps per measurement (default 10)")
    results.add_flag(ap)
    args = ap.parse_args()
    rows, ratios = [], {k: [] for k in KEYS}
    for r in range(1, args.rounds + 1):
        got = {d: standard_work(repeats=args.repeats, design=d) for d in ("anchored", "dreamer")}
        for k in KEYS:
            ratios[k].append(got["anchored"][k] / got["dreamer"][k])
        rows.append([r] + [got[d][k] for k in KEYS for d in ("anchored", "dreamer")]
                    + [f"{ratios[k][-1]:.2f}" for k in KEYS])
    med = {k: statistics.median(v) for k, v in ratios.items()}
    rows.append(["median", "", "", "", ""] + [f"{med[k]:.2f}" for k in KEYS])
    header = ["round", "anchored step ms", "dreamer step ms", "anchored imagine s", "dreamer imagine s",
              "step ratio", "imagine ratio"]
    verdict = ", ".join(f"{k} x{med[k]:.2f} ({'PASS' if med[k] <= TARGET else 'MISS'}, target <= x{TARGET})"
                        for k in KEYS)
    text = results.table(header, rows) + f"\n\nanchored over dreamer, median of {args.rounds} rounds: {verdict}"
    print(text)
    if args.results:
        results.write_section("worldmodel-designs-speed", text, args.results)
        print(f"wrote section worldmodel-designs-speed of {args.results}")


if __name__ == "__main__":
    main()
