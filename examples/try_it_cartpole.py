"""The seed chapter's Try It on cartpole-swingup: collect episodes, train an RSSM, imagine 40 steps from 5
observed ones, plot four state dimensions, report the normalised MSE at horizons 5, 10, 20 and 40, and whether the
world model beats persistence and ARX at every horizon from 5 on.

    python examples/try_it_cartpole.py [--episodes 40] [--steps 2000] [--out recordings/try-it] [--results [FILE]]

The world model is scored against persistence and ARX on the held-out episodes by ``worldmodel evaluate``
(metrics.json, nmse_vs_horizon.png, traces.png in OUT/evaluation); this script adds tryit.png: for one held-out
episode, the observed context, what happened, and the imagined median with its 5-95 % band from 16 samples, for
cart position, pole angle, cart velocity and pole angular velocity. ``--results`` writes the table into
docs/results.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch

import common
from worldmodel.config import run_config_from_dict
from worldmodel.data.loader import load
from worldmodel.evaluation.openloop import rollout
from worldmodel.checkpoint import load_model

CONTEXT, HORIZON = 5, 40


def state_dimensions(obs: np.ndarray, near: float | None = None) -> dict[str, np.ndarray]:
    """cartpole's observation (..., T, 5) = position (cart x, cos, sin of the pole angle), velocity (cart, pole)
    -> the four state dimensions. The pole angle is unwrapped along time, and with ``near`` every trajectory is
    shifted by whole turns so that it starts within half a turn of that angle."""
    angle = np.unwrap(np.arctan2(obs[..., 2], obs[..., 1]), axis=-1)
    if near is not None:
        angle = angle + 2 * np.pi * np.round((near - angle[..., :1]) / (2 * np.pi))
    return {"cart position (m)": obs[..., 0], "pole angle (rad)": angle,
            "cart velocity (m/s)": obs[..., 3], "pole angular velocity (rad/s)": obs[..., 4]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--episode-steps", type=int, default=500)
    ap.add_argument("--policy", default="ou", help="uniform, repeat or ou (smooth, explores more of the swing)")
    ap.add_argument("--steps", type=int, default=2000, help="optimiser steps")
    ap.add_argument("--obs-loss", default="gaussian_nll", choices=("gaussian_nll", "symlog_mse"),
                    help="reconstruction loss; the Gaussian NLL learns each dimension's spread and fits the first "
                         "horizons of this noise-free plant more closely than symlog MSE, train's default "
                         "(docs/results.md)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--again", action="store_true", help="retrain even if a finished run is there")
    ap.add_argument("--out", type=Path, default=Path("recordings/try-it"))
    from worldmodel.results import add_flag, code, write_section

    add_flag(ap)
    args = ap.parse_args()

    data = common.simulate("dmc:cartpole-swingup", args.out / "data", args.episodes, args.episode_steps, args.seed,
                           "--policy", args.policy)
    run = common.train(data, args.out / "model", args.steps, args.seed, "--deter", 128, "--hidden", 128,
                       "--stoch", 16, "--classes", 16, "--seq", 64, "--context", CONTEXT, "--validation-fraction", 0.2,
                       "--obs-loss", args.obs_loss, again=args.again)
    report = common.evaluate(("rssm", run), data, args.out / "evaluation", "--context", CONTEXT, "--horizon",
                             HORIZON, "--samples", 16, "--seed", args.seed)

    model, state = load_model(run / "checkpoint.pt")
    cfg = run_config_from_dict(state["config"])
    episode = load([data], cfg.data, cfg.train.seq).val[0]
    start = len(episode) // 3
    obs, act = episode.obs[None, start:start + CONTEXT + HORIZON], episode.action[None, start:start + CONTEXT + HORIZON]
    torch.manual_seed(args.seed)
    pred = rollout(model, obs, act, CONTEXT, HORIZON, samples=16)[:, 0]  # (K, H, O)
    real = state_dimensions(obs[0])
    imagined = state_dimensions(pred, near=float(real["pole angle (rad)"][CONTEXT]))
    t = np.arange(CONTEXT + HORIZON)
    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True, constrained_layout=True)
    for ax, name in zip(axes, real):
        ax.plot(t, real[name], "k", lw=1, label="real")
        ti = t[CONTEXT:]
        ax.fill_between(ti, np.percentile(imagined[name], 5, 0), np.percentile(imagined[name], 95, 0), alpha=0.3,
                        label="imagined 5-95 %")
        ax.plot(ti, np.median(imagined[name], 0), lw=1.2, label="imagined median")
        ax.axvspan(0, CONTEXT - 1, color="0.9", label="observed context")
        ax.set_ylabel(name, fontsize=8)
    axes[0].legend(fontsize=7, ncol=4)
    axes[-1].set_xlabel(f"step ({episode.name}, from step {start})")
    common.save(fig, args.out / "tryit.png")

    print("\nnormalised MSE (1 = training mean) after 5 observed steps:")
    tab = common.table(report, horizons=(5, 10, 20, 40))
    print(tab)
    worse = [h for h in range(5, HORIZON + 1) if report["models"]["rssm"]["nmse"]["mean"][h - 1]
             >= min(report["models"][b]["nmse"]["mean"][h - 1] for b in report["models"] if b != "rssm")]
    verdict = ("the RSSM beats persistence and ARX at every horizon >= 5" if not worse else
               f"the RSSM does not beat both baselines at horizons {worse}")
    print(verdict)
    if args.results:
        body = (f"Normalised MSE (1 = training mean) after {CONTEXT} observed steps: {args.episodes} episodes of "
                f"{args.episode_steps} steps ({args.policy} policy), a 128-wide RSSM (16 x 16) trained {args.steps} "
                f"steps with {args.obs_loss}, seed {args.seed}.\n\n" + code(tab + "\n" + verdict))
        print(f"wrote section try-it-cartpole of {write_section('try-it-cartpole', body, args.results)}")
    print(f"\nplots: {args.out / 'tryit.png'}, {args.out / 'evaluation' / 'nmse_vs_horizon.png'}, "
          f"{args.out / 'evaluation' / 'traces.png'}; numbers: {args.out / 'evaluation' / 'metrics.json'}")


if __name__ == "__main__":
    main()
