"""The seed chapter's experiments, one command each: train the variants on the same data and step budget,
evaluate them on the same held-out windows, plot the overlay.

    python examples/experiments.py capacity [--plant dmc:pendulum-swingup] [--steps 1500]
    python examples/experiments.py beta     [--plant cstr] [--betas 0.1 0.5 1 2]
    python examples/experiments.py collapse [--plant dmc:pendulum-swingup]
    python examples/experiments.py all
    (rollout cost vs horizon, RSSM against transformer: python examples/rollout_cost.py)

capacity: categorical stochastic state of 4 x 4, 16 x 16 and 32 x 32; normalised MSE vs horizon and the Lab
          horizon (first horizon above 0.1) of each.
beta:     KL weight sweep: kl_dyn = beta, kl_rep = beta / 5 (DreamerV3's 0.5 / 0.1 ratio); one-step against
          five-step open-loop accuracy.
collapse: Gaussian against categorical posterior: the KL(posterior || prior) per step during training (a
          collapsed posterior sits at the free-bits floor and carries no information), and the prediction it
          gives.

Everything goes under --out (default recordings/experiments/PLANT); data and finished runs are reused when the
script runs again (--again retrains). Small defaults, so that each experiment runs on a laptop CPU.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib.pyplot as plt

import common

SMALL = ("--deter", 128, "--hidden", 128, "--validation-fraction", 0.2)
"""The model size of every variant (the categorical size is what the capacity experiment varies)."""


def data_for(args) -> Path:
    extra = ("--no-disturbances",) if args.no_disturbances else ()
    return common.simulate(args.plant, args.out / "data", args.runs, args.run_steps, args.seed, *extra)


def train(args, data: Path, name: str, *flags) -> Path:
    return common.train(data, args.out / "runs" / name, args.steps, args.seed, *SMALL, "--seq", args.seq, *flags,
                        again=args.again)


def capacity(args) -> dict:
    data = data_for(args)
    runs = {f"{n}x{n}": train(args, data, f"cat{n}x{n}", "--stoch", n, "--classes", n) for n in (4, 16, 32)}
    first, *rest = runs
    report = common.evaluate((first, runs[first]), data, args.out / "capacity", "--horizon", args.horizon,
                             "--samples", args.samples, compare={n: runs[n] for n in rest})
    common.nmse_overlay(report, args.out / "capacity" / "overlay.png",
                        f"{args.plant}: stochastic capacity (same data, {args.steps} steps)")
    return report


def beta(args) -> dict:
    data = data_for(args)
    runs = {f"beta{b:g}": train(args, data, f"beta{b:g}", "--kl-dyn", b, "--kl-rep", b / 5, "--stoch", 16,
                                 "--classes", 16) for b in args.betas}
    first, *rest = runs
    report = common.evaluate((first, runs[first]), data, args.out / "beta", "--horizon", max(5, args.horizon),
                             "--samples", args.samples, compare={n: runs[n] for n in rest})
    fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
    for h, marker in ((1, "o-"), (5, "s-")):
        ax.plot(args.betas, [report["models"][n]["nmse"]["mean"][h - 1] for n in runs], marker,
                label=f"horizon {h}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("beta = kl_dyn (kl_rep = beta / 5)")
    ax.set_ylabel("normalised MSE")
    ax.set_title(f"{args.plant}: KL weight vs 1- and 5-step error", fontsize=10)
    ax.legend()
    common.save(fig, args.out / "beta" / "beta.png")
    return report


def collapse(args) -> dict:
    data = data_for(args)
    runs = {"categorical": train(args, data, "cat16x16", "--stoch", 16, "--classes", 16),
            "gaussian": train(args, data, "gaussian16", "--stochastic", "gaussian", "--stoch", 16)}
    report = common.evaluate(("categorical", runs["categorical"]), data, args.out / "collapse", "--horizon",
                             args.horizon, "--samples", args.samples, compare={"gaussian": runs["gaussian"]})
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    for name, run in runs.items():
        steps, kl = common.curves(run, "kl")
        ax.plot(steps, kl, label=name)
        cfg = json.loads((run / "config.json").read_text())
        mean = report["models"][name]["nmse"]["mean"]
        bx.plot(range(1, len(mean) + 1), mean, label=name)
    ax.axhline(cfg["config"]["model"]["free_nats"], color="k", ls=":", lw=0.8, label="free bits")
    ax.set_xlabel("training step")
    ax.set_ylabel("KL(posterior || prior) per step, nats")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title("posterior information during training")
    bx.set_yscale("log")
    bx.set_xlabel("horizon")
    bx.set_ylabel("normalised MSE")
    bx.legend()
    bx.set_title("open-loop prediction")
    common.save(fig, args.out / "collapse" / "collapse.png")
    return report


EXPERIMENTS = {"capacity": capacity, "beta": beta, "collapse": collapse}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("experiment", choices=[*EXPERIMENTS, "all"])
    ap.add_argument("--plant", default="dmc:pendulum-swingup", help="cstr, dmc:DOMAIN-TASK or gym:ENV_ID")
    ap.add_argument("--runs", type=int, default=40, help="runs simulated")
    ap.add_argument("--run-steps", type=int, default=500, help="samples per run")
    ap.add_argument("--steps", type=int, default=1500, help="optimiser steps of every variant")
    ap.add_argument("--seq", type=int, default=64)
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--betas", type=float, nargs="+", default=[0.1, 0.5, 1.0, 2.0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-disturbances", action="store_true", help="reactor: hold the feed at nominal")
    ap.add_argument("--again", action="store_true", help="retrain runs that are already there")
    ap.add_argument("--out", type=Path, default=None, help="default recordings/experiments/PLANT")
    args = ap.parse_args()
    args.out = args.out or Path("recordings/experiments") / args.plant.replace(":", "-")
    for name in EXPERIMENTS if args.experiment == "all" else [args.experiment]:
        report = EXPERIMENTS[name](args)
        print(f"\n{name} on {args.plant}:\n{common.table(report)}")
        print(f"plots and metrics.json in {args.out / name}\n")


if __name__ == "__main__":
    main()
