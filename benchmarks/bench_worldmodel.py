#!/usr/bin/env python
"""Speed of the world model's standard work against the issue's targets, and against a plain per-step version.

Standard work: obs 8, action 2, deter 256, hidden 256, 32 x 32 categorical, MLP decoder 2 x 256; one training step
(forward, backward, AdamW) on batch 16 x 50; imagination of 1000 trajectories x 50 steps with decoding.
The plain version runs prior, posterior and decoder inside the time loop, as the textbook listing does, with the
same layer sizes: only the placement of the work differs.

Both precisions are timed: float32, and bfloat16 matmul operands (mixed precision; fast where the CPU has AMX).

    python benchmarks/bench_worldmodel.py [--repeats 20] [--json] [--skip-plain] [--results [FILE]]
    (--results: the table into docs/results.md, section worldmodel-speed)
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
import torch.nn.functional as F
from torch import nn

from worldmodel.training.bench import standard_work

TARGETS = {"train_step_ms": 80.0, "imagine_s": 0.5}


class PlainRSSM(nn.Module):
    """Per-step everything: the style the project replaces (for the comparison only)."""

    def __init__(self, obs=8, act=2, deter=256, hidden=256, stoch=32, classes=32):
        super().__init__()
        self.stoch, self.classes = stoch, classes
        Z = stoch * classes
        self.gru = nn.GRUCell(Z + act, deter)
        self.prior = nn.Sequential(nn.Linear(deter, hidden), nn.ELU(), nn.Linear(hidden, Z))
        self.post = nn.Sequential(nn.Linear(deter + obs, hidden), nn.ELU(), nn.Linear(hidden, Z))
        self.dec = nn.Sequential(nn.Linear(deter + Z, 256), nn.ELU(), nn.Linear(256, 256), nn.ELU(),
                                 nn.Linear(256, obs))

    def _sample(self, logits):
        logits = logits.view(-1, self.stoch, self.classes)
        probs = logits.softmax(-1)
        idx = torch.distributions.Categorical(probs=probs).sample()
        one_hot = F.one_hot(idx, self.classes).float()
        return (one_hot + probs - probs.detach()).flatten(1), probs

    def loss(self, obs, act):
        B, T, _ = obs.shape
        h = obs.new_zeros(B, self.gru.hidden_size)
        z = obs.new_zeros(B, self.stoch * self.classes)
        total = 0.0
        for t in range(T):
            h = self.gru(torch.cat([z, act[:, t]], -1), h)
            prior_p = self.prior(h).view(-1, self.stoch, self.classes).softmax(-1)
            z, post_p = self._sample(self.post(torch.cat([h, obs[:, t]], -1)))
            recon = self.dec(torch.cat([h, z], -1))
            kl = (post_p * (post_p.clamp_min(1e-8).log() - prior_p.clamp_min(1e-8).log())).sum((-2, -1))
            total = total + ((recon - obs[:, t]) ** 2).sum(-1).mean() + kl.clamp_min(1.0).mean()
        return total / T

    @torch.no_grad()
    def imagine(self, h, z, act):
        outs = []
        for t in range(act.shape[1]):
            h = self.gru(torch.cat([z, act[:, t]], -1), h)
            z, _ = self._sample(self.prior(h))
            outs.append(self.dec(torch.cat([h, z], -1)))
        return torch.stack(outs, 1)


def plain_figures(repeats: int) -> dict:
    torch.manual_seed(0)
    m = PlainRSSM()
    opt = torch.optim.Adam(m.parameters(), lr=1e-4)
    obs, act = torch.randn(16, 50, 8), torch.randn(16, 50, 2)
    steps = []
    for i in range(2 + repeats):
        t0 = time.perf_counter()
        loss = m.loss(obs, act)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i >= 2:
            steps.append(time.perf_counter() - t0)
    h, z, a = torch.zeros(1000, 256), torch.zeros(1000, 1024), torch.randn(1000, 50, 2)
    imag = []
    for i in range(1 + max(1, repeats // 3)):
        t0 = time.perf_counter()
        m.imagine(h, z, a)
        if i >= 1:
            imag.append(time.perf_counter() - t0)
    return {"plain_train_step_ms": round(1e3 * statistics.median(steps), 1),
            "plain_imagine_s": round(statistics.median(imag), 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--skip-plain", action="store_true", help="do not time the plain per-step version")
    from worldmodel import results

    results.add_flag(ap)
    args = ap.parse_args()
    runs = {p: standard_work(repeats=args.repeats, precision=p) for p in ("float32", "bfloat16")}
    plain = {} if args.skip_plain else plain_figures(max(3, args.repeats // 2))
    if args.results:
        results.write_section("worldmodel-speed", markdown(runs, plain, args.repeats), args.results)
    if args.json:
        print(json.dumps({"standard_work": runs, **plain}))
        return
    first = runs["float32"]
    print(f"torch {first['torch']}, {first['threads']} threads, {first['parameters']:,} parameters")
    for precision, figures in runs.items():
        for key, target in TARGETS.items():
            value = figures[key]
            base = plain.get(f"plain_{key}")
            ratio = f"  plain per-step version (float32): {base} ({base / value:.1f}x slower)" if base else ""
            print(f"{precision:<9} {key:<14} {value:>9}   target <= {target:<5} "
                  f"{'PASS' if value <= target else 'MISS'}{ratio}")
    if args.results:
        print(f"wrote section worldmodel-speed of {args.results}")


def markdown(runs: dict, plain: dict, repeats: int) -> str:
    """The figures as a table for docs/results.md: one row per precision, the plain version last."""
    from worldmodel.results import table

    first = runs["float32"]
    rows = [[p, f"{f['train_step_ms']} ms", f"{f['imagine_s']} s"] for p, f in runs.items()]
    if plain:
        rows.append(["plain per-step version, float32", f"{plain['plain_train_step_ms']} ms",
                     f"{plain['plain_imagine_s']} s"])
    return (f"torch {first['torch']}, {first['threads']} threads, {first['parameters']:,} parameters; medians of "
            f"{repeats} training steps and {max(1, repeats // 2)} imaginations.\n\n"
            + table(["precision", f"training step (target <= {TARGETS['train_step_ms']:g} ms)",
                     f"imagine 1000 x 50 with decoding (target <= {TARGETS['imagine_s']:g} s)"], rows))


if __name__ == "__main__":
    main()
