"""Rollout cost vs horizon: RSSM against the causal transformer, measured (the seed chapter's O(H) vs O(H^2)).

    python examples/rollout_cost.py [--batch 64] [--horizons 10 25 50 100 200 400] [--out recordings/rollout-cost]
                                    [--results [FILE]]   (the table into docs/results.md)

Times ``imagine`` (no decoding) for the RSSM, the transformer with its KV cache (one new token per step, attention
over the history: O(H) tokens of work per step, O(H^2) overall in attention) and the transformer recomputing every
imagined token at every step (what a transformer without a cache does). Untrained models of the standard sizes
(deter 256, 32 x 32 categorical); the transformer's context is made longer than the longest horizon so that no
window caps the history. Writes cost.json and cost.png; prints a table and where they went.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from worldmodel import __version__  # noqa: E402
from plants.files import write_atomic, write_text_atomic  # noqa: E402
from worldmodel.config import ModelConfig  # noqa: E402
from worldmodel.model.world_model import DataSpec, WorldModel  # noqa: E402


def time_imagine(model: WorldModel, start: dict, actions: torch.Tensor, repeats: int, **kw) -> float:
    """Median seconds of ``model.dynamics.imagine`` over ``repeats`` calls (after one warm-up call)."""
    norm = model.norm_action(actions)
    times = []
    for i in range(repeats + 1):
        t0 = time.perf_counter()
        model.dynamics.imagine(start, norm, **kw)
        if i:
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=64, help="trajectories imagined at once")
    ap.add_argument("--horizons", type=int, nargs="+", default=[10, 25, 50, 100, 200, 400])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-cache-up-to", type=int, default=200,
                    help="longest horizon timed for the transformer without its cache (it grows as H^2)")
    ap.add_argument("--out", type=Path, default=Path("recordings/rollout-cost"))
    from worldmodel.results import add_flag, table, write_section

    add_flag(ap)
    args = ap.parse_args()
    torch.manual_seed(0)
    spec = DataSpec((("obs", 8),), 2)
    longest = max(args.horizons)
    models = {"rssm": WorldModel(ModelConfig(), spec).eval(),
              "transformer": WorldModel(ModelConfig(kind="transformer", transformer_context=longest + 16),
                                        spec).eval()}
    B = args.batch
    rows = []
    with torch.no_grad():
        starts = {name: m.observe(torch.randn(B, 8, 8), torch.randn(B, 8, 2), torch.zeros(B, 8, dtype=torch.bool))
                  ["state"] for name, m in models.items()}
        for H in args.horizons:
            actions = torch.randn(B, H, 2)
            row = {"horizon": H,
                   "rssm_s": time_imagine(models["rssm"], starts["rssm"], actions, args.repeats),
                   "transformer_cached_s": time_imagine(models["transformer"], starts["transformer"], actions,
                                                        args.repeats, cache=True)}
            if H <= args.no_cache_up_to:
                row["transformer_uncached_s"] = time_imagine(models["transformer"], starts["transformer"],
                                                             actions, max(1, args.repeats // 2), cache=False)
            rows.append(row)
            print("  ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()),
                  flush=True)
    # growth exponents from the two longest horizons measured: cost ~ H^p
    def exponent(key):
        pts = [(r["horizon"], r[key]) for r in rows if key in r][-2:]
        if len(pts) < 2:
            return None
        (h1, t1), (h2, t2) = pts
        return round(float(torch.log(torch.tensor(t2 / t1)) / torch.log(torch.tensor(h2 / h1))), 2)

    result = {"batch": B, "threads": torch.get_num_threads(), "torch": torch.__version__, "worldmodel": __version__,
              "rows": rows, "exponent": {k: exponent(k) for k in ("rssm_s", "transformer_cached_s",
                                                                   "transformer_uncached_s")}}
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.out / "cost.json", json.dumps(result, indent=1))
    fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
    for key, label in (("rssm_s", "RSSM"), ("transformer_cached_s", "transformer, KV cache"),
                       ("transformer_uncached_s", "transformer, no cache")):
        pts = [(r["horizon"], r[key]) for r in rows if key in r]
        ax.loglog(*zip(*pts), "o-", label=f"{label} (~H^{result['exponent'][key]})")
    ax.set_xlabel("horizon H (steps)")
    ax.set_ylabel(f"imagine time for {B} trajectories (s)")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    write_atomic(args.out / "cost.png", lambda p: fig.savefig(p, dpi=120))
    print(f"growth exponents (cost ~ H^p between the two longest horizons): {result['exponent']}")
    print(f"wrote {args.out / 'cost.json'} and {args.out / 'cost.png'}")
    if args.results:
        cells = [[r["horizon"], *(f"{r[k]:.3g} s" if k in r else "-" for k in
                                  ("rssm_s", "transformer_cached_s", "transformer_uncached_s"))] for r in rows]
        e = result["exponent"]
        body = (f"`imagine` of {B} trajectories, untrained standard-size models, medians of {args.repeats} "
                f"(torch {torch.__version__}, {result['threads']} threads); growth exponents between the two longest "
                f"horizons (cost ~ H^p): RSSM {e['rssm_s']}, transformer with KV cache {e['transformer_cached_s']}, "
                f"without {e['transformer_uncached_s']}.\n\n"
                + table(["horizon H", "RSSM", "transformer, KV cache", "transformer, no cache"], cells))
        print(f"wrote section rollout-cost of {write_section('rollout-cost', body, args.results)}")


if __name__ == "__main__":
    main()
