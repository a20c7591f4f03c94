"""The seed chapter's Lab: how far ahead can a world model of the pendulum predict, and how does that depend on
the stochastic capacity (4 x 4, 16 x 16, 32 x 32 categoricals)?

    python examples/lab_pendulum.py [--steps 1500] [--out recordings/lab]

The prediction horizon is the first horizon at which the mean normalised MSE on held-out episodes exceeds 0.1.
Runs examples/experiments.py's capacity experiment on dmc:pendulum-swingup; prints the table and where the
overlay plot went. It trains three models: the slowest of the examples.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import common
import experiments


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--steps", type=int, default=1500, help="optimiser steps of each model")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--again", action="store_true")
    ap.add_argument("--out", type=Path, default=Path("recordings/lab"))
    a = ap.parse_args()
    args = argparse.Namespace(plant="dmc:pendulum-swingup", runs=a.episodes, run_steps=500, steps=a.steps, seq=64,
                              horizon=100, samples=8, seed=a.seed, no_disturbances=False, again=a.again, out=a.out)
    report = experiments.capacity(args)
    print("\nprediction horizon (first horizon with normalised MSE > 0.1) by stochastic capacity:")
    for name in ("4x4", "16x16", "32x32"):
        lab = report["models"][name]["lab_horizon"]
        print(f"  {name:>6}: {lab if lab is not None else '> ' + str(args.horizon)} steps")
    print("\n" + common.table(report, horizons=(1, 10, 25, 50, 100)))
    print(f"\noverlay: {a.out / 'capacity' / 'overlay.png'}; numbers: {a.out / 'capacity' / 'metrics.json'}")


if __name__ == "__main__":
    main()
