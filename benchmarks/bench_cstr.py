#!/usr/bin/env python
"""Speed figures for the reactor campaign, each timing the median of --repeats runs where affordable.

1. Batch integration: plants.reactor.simulate.simulate() over all runs (planning + integration, no sensors), reactor-steps/s,
   and the share of runs that ignite (max T > 370 K) or run away.
2. Accuracy of that batch path against a tight DOP853 reference, on a few igniting and a few quiet runs.
3. Plain-loop baseline: per-run, per-interval solve_ivp (Radau and LSODA), timed on a few runs, extrapolated.
4. End to end: plants.reactor.campaign.run_campaign() with 2 workers into a temp folder under /tmp; size on disk.
5. Loading: plants.recording.read_many() cold (fresh cache folder; the OS page cache stays warm) and from cache.

    python benchmarks/bench_cstr.py [--runs 1000] [--steps 600] [--repeats 3] [--json] [--skip-baseline] ...
                                    [--results [FILE]]   (the table into docs/results.md, section cstr-speed)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

SEED = 0
IGNITION_K = 370.0
REFERENCE = dict(integrator="solve_ivp", method="DOP853", rtol=1e-12, atol=[1e-14, 1e-14, 1e-12, 1e-12])
STATES = (("Ca_mol_per_L", 1e-3), ("Cb_mol_per_L", 1e-3), ("T_K", 0.0), ("Tj_K", 0.0))  # (name, error floor)


class Report:
    """Collects figures; prints one line per figure as it comes (text mode) or one JSON object at the end."""

    def __init__(self, as_json: bool):
        self.as_json, self.data = as_json, {"machine": {}, "figures": {}}
        self.shown: dict[str, str] = {}  # key -> the value as printed

    def info(self, key: str, value) -> None:
        self.data["machine"][key] = value
        if not self.as_json:
            print(f"{key:<10} {value}", flush=True)

    def add(self, key, label, value, unit, fmt="{:,.3g}", target=None, detail="") -> None:
        self.shown[key] = fmt.format(value)
        ok = None if target is None else (value >= target[1] if target[0] == ">=" else value <= target[1])
        self.data["figures"][key] = {"label": label, "value": value, "unit": unit, "detail": detail,
                                     "target": None if target is None else f"{target[0]} {target[1]:g}", "pass": ok}
        if not self.as_json:
            tgt = "" if target is None else f"[target {target[0]} {target[1]:,g}]"
            verdict = "" if ok is None else ("PASS" if ok else "MISS")
            line = f"{label:<58} {fmt.format(value):>10} {unit:<11} {tgt:<22} {verdict:<4}  {detail}"
            print(line.rstrip(), flush=True)

    def finish(self) -> None:
        if self.as_json:
            print(json.dumps(self.data, indent=2))

    def markdown(self) -> str:
        """The machine lines and one table row per figure, for docs/results.md."""
        from worldmodel.results import table

        rows = [[f["label"], f"{self.shown[key]} {f['unit']}".strip(), f["target"] or "",
                 "" if f["pass"] is None else ("PASS" if f["pass"] else "MISS"), f["detail"]]
                for key, f in self.data["figures"].items()]
        info = "".join(f"- {k}: {v}\n" for k, v in self.data["machine"].items() if k != "kept")
        return info + "\n" + table(["what", "figure", "target", "", "detail"], rows)


def median_time(fn, repeats: int):
    """Median wall time of ``repeats`` calls of fn(), and the last call's result."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def versions() -> str:
    from plants import provenance

    names = ("numpy", "scipy", "mcap", "mcap-protobuf-support", "protobuf", "worldmodel-workbench")
    return ", ".join(f"{name} {v}" for name, v in provenance.versions(*names).items())


def spread(items: list, n: int) -> list:
    """n items evenly spaced over the list."""
    return [items[i] for i in np.linspace(0, len(items) - 1, n).round().astype(int)] if n and items else []


def max_rel_error(runs, refs) -> tuple[float, str]:
    """Largest componentwise |x - x_ref| / max(|x_ref|, floor) over runs, samples and states, and where."""
    worst, where = 0.0, ""
    for run, ref in zip(runs, refs):
        for name, floor in STATES:
            err = np.abs(run.state[name] - ref.state[name]) / np.maximum(np.abs(ref.state[name]), floor)
            if err.max() > worst:
                worst, where = float(err.max()), f"{name} of run {run.plan.index}"
    return worst, where


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=1000, help="runs in the campaign (default 1000)")
    ap.add_argument("--steps", type=int, default=600, help="samples per run (default 600)")
    ap.add_argument("--repeats", type=int, default=3, help="timings per figure, median reported (default 3)")
    ap.add_argument("--json", action="store_true", help="print one JSON object at the end instead of text lines")
    ap.add_argument("--skip-baseline", action="store_true", help="skip the plain solve_ivp loop (3.)")
    ap.add_argument("--skip-e2e", action="store_true", help="skip run_campaign and read_many (4., 5.)")
    ap.add_argument("--keep", action="store_true", help="keep the temp folder of recordings and caches")
    from worldmodel.results import add_flag, cpu_model, write_section

    add_flag(ap)
    args = ap.parse_args()

    import plants
    from plants.reactor.campaign import run_campaign
    from plants.recording import read_many
    from plants.reactor.simulate import ReactorCampaign, simulate

    rep = Report(args.json)
    rep.info("machine", f"{os.cpu_count()} CPUs, {cpu_model()}, {platform.platform()}")
    rep.info("python", f"{platform.python_implementation()} {platform.python_version()}")
    rep.info("packages", f"{versions()}, plants {plants.__version__}")
    rep.info("campaign", f"ReactorCampaign(steps={args.steps}) defaults, {args.runs} runs, seed {SEED}, "
                         f"{args.repeats} repeats")
    cfg = ReactorCampaign(steps=args.steps)
    steps_total = args.runs * args.steps

    # 1. Batch integration throughput.
    t_batch, results = median_time(lambda: simulate(cfg, SEED, range(args.runs)), args.repeats)
    rep.add("batch_seconds", f"1. batch simulate(), {args.runs} runs x {args.steps} steps", t_batch, "s")
    rep.add("batch_steps_per_s", "1. batch integration throughput", steps_total / t_batch, "steps/s",
            fmt="{:,.0f}", target=(">=", 300_000))
    igniting = [r.plan.index for r in results if r.state["T_K"].max() > IGNITION_K]
    runaway = sum(any(e["kind"] == "runaway" for e in r.events) for r in results)
    rep.add("ignition_share", f"1. share of runs igniting (max T > {IGNITION_K:g} K)", 100 * len(igniting) / args.runs,
            "%", fmt="{:.1f}", target=(">=", 10), detail=f"{len(igniting)} of {args.runs}")
    rep.add("runaway_share", f"1. share of runs with a runaway event (T > {cfg.safety_limit_K:g} K)",
            100 * runaway / args.runs, "%", fmt="{:.1f}", detail=f"{runaway} of {args.runs}")

    # 2. Accuracy of the batch path (the arrays of step 1) against a tight reference.
    quiet = [i for i in range(args.runs) if i not in set(igniting)]
    subset = sorted(igniting[:4] + quiet[:8 - len(igniting[:4])])
    refs = simulate(cfg, SEED, subset, **REFERENCE)
    err, where = max_rel_error([results[i] for i in subset], refs)
    n_ign = len(set(subset) & set(igniting))
    rep.add("max_rel_error", f"2. max rel. error vs DOP853 rtol 1e-12, {len(subset)} runs ({n_ign} igniting)",
            err, "", fmt="{:.2e}", target=("<=", 1e-4), detail=f"worst: {where}; runs {subset}")

    # 3. Plain-loop baseline, timed on a few runs spread over the campaign and extrapolated (linear in runs);
    # igniting runs cost the loop ~15-30 % more, so the subset holds them in the campaign's proportion.
    if not args.skip_baseline:
        n_base = min(10, args.runs)
        n_hot = round(n_base * len(igniting) / args.runs)
        base = sorted(set(spread(igniting, n_hot) + spread(quiet, n_base - n_hot)))
        scale = args.runs / len(base)
        extrapolated = {}
        for method in ("Radau", "LSODA"):
            t, _ = median_time(lambda: simulate(cfg, SEED, base, integrator="solve_ivp", method=method), args.repeats)
            extrapolated[method] = t * scale
            rep.add(f"loop_{method.lower()}_seconds",
                    f"3. solve_ivp {method} loop, EXTRAPOLATED to {args.runs} runs", t * scale, "s", fmt="{:,.1f}",
                    detail=f"timed {t:.2f} s on {len(base)} runs ({len(set(base) & set(igniting))} igniting)")
        best = min(extrapolated, key=extrapolated.get)
        rep.add("speedup", f"3. speed-up of batch vs faster loop ({best}, extrapolated)",
                extrapolated[best] / t_batch, "x", fmt="{:,.1f}", target=(">=", 100))

    # 4. End to end, and 5. loading, in one temp folder.
    if not args.skip_e2e:
        root = Path(tempfile.mkdtemp(prefix="bench_cstr_", dir="/tmp"))
        try:
            times = []
            for k in range(args.repeats):  # a fresh folder each time; only the last is kept for loading
                if k:
                    shutil.rmtree(root / f"runs-{k - 1}")
                folder = root / f"runs-{k}"
                t0 = time.perf_counter()
                run_campaign(cfg, folder, runs=args.runs, seed=SEED, workers=2)
                times.append(time.perf_counter() - t0)
            files = sorted(folder.glob("*.mcap"))
            stats = [p.stat() for p in files]
            on_disk, apparent = sum(s.st_blocks * 512 for s in stats), sum(s.st_size for s in stats)
            rep.add("e2e_seconds", f"4. run_campaign, {args.runs} runs, workers=2", statistics.median(times), "s",
                    fmt="{:.1f}", target=("<=", 60), detail=f"all: {', '.join(f'{t:.1f}' for t in times)} s")
            rep.add("disk_MB", f"4. size on disk, {len(files)} files", on_disk / 1e6, "MB", fmt="{:,.1f}",
                    detail=f"{apparent / 1e6:,.1f} MB apparent, {apparent / 1e3 / max(1, len(files)):,.0f} kB/run")

            cold = []
            for k in range(args.repeats):  # each cold read gets a fresh, empty cache folder
                os.environ["WORLDMODEL_CACHE"] = str(root / f"cache-{k}")
                t0 = time.perf_counter()
                recs = read_many(folder)
                cold.append(time.perf_counter() - t0)
                assert len(recs) == args.runs, f"read {len(recs)} recordings, expected {args.runs}"
            rep.add("load_cold_seconds", "5. read_many cold (no cache entry; warm page cache)",
                    statistics.median(cold), "s", fmt="{:.2f}", target=("<=", 20), detail="includes cache write")
            t_cached, recs = median_time(lambda: read_many(folder), max(3, args.repeats))
            assert len(recs) == args.runs
            rep.add("load_cached_seconds", "5. read_many from cache (memory-mapped columns)", t_cached, "s",
                    fmt="{:.3f}", target=("<=", 1))
        finally:
            if args.keep:
                rep.info("kept", str(root))
            else:
                shutil.rmtree(root, ignore_errors=True)
    rep.finish()
    if args.results:
        path = write_section("cstr-speed", rep.markdown(), args.results)
        if not args.json:
            print(f"wrote section cstr-speed of {path}")


if __name__ == "__main__":
    main()
