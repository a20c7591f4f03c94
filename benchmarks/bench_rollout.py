#!/usr/bin/env python
"""Speed of ``worldmodel rollout``: Rerun logging alone, and whole rollouts (compute and write) of 1000-step runs.

- write: a 1000-step run with 20 scalar channels, 16 samples, a forecast every 10 steps over 20 (synthetic arrays,
  so that only the logging and the file are timed: ``worldmodel.rerun.writer.log_run`` through ``send_columns``);
- rollout cstr: a simulated 1000-step reactor run (5 sensors and a 128-wavelength spectrum), default flags, the
  default model size (deter 256, 32 x 32 categorical; untrained weights: the speed does not depend on training);
- rollout walker: a 1000-step dmc:walker-walk episode (24 observation columns), the same model size.

Medians of --repeats, after one warm-up; process start and checkpoint loading are not included.

    python benchmarks/bench_rollout.py [--repeats 5] [--json] [--results [FILE]]
    (--results: the table into docs/results.md, section rollout-speed)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from worldmodel.rerun import rollout, writer
from worldmodel.config import DataConfig, RunConfig
from worldmodel.data.loader import load
from worldmodel.training.trainer import build_model

TARGET_S = 5.0
"""'A few seconds'."""


def synthetic(T: int = 1000, channels: int = 20, cfg: rollout.RolloutConfig = rollout.RolloutConfig()):
    """A RunRollout of random values with the shapes of a real one."""
    rng = np.random.default_rng(0)
    anchors = rollout.anchors_of(T, cfg)
    N, H, O = len(anchors), cfg.horizon, channels
    q = np.sort(rng.normal(size=(3, N, H + 1, O)).astype(np.float32), axis=0)
    fc = rollout.Forecast(anchors, q, q[1], np.ones((N, H + 1, O), np.float32), T)
    columns = tuple(("/plant/sensors", f"s{i}", 1) for i in range(O))
    return rollout.RunRollout("run-00000.mcap", "synthetic", np.arange(T, dtype=np.int64) * 6_000_000_000, columns,
                              {c[:2]: "1" for c in columns}, rng.normal(size=(T, O)),
                              rng.normal(size=(T, O)).astype(np.float32), rng.random(T, np.float32),
                              rng.random((T, 32), np.float32), fc,
                              [{"label": "fault: test", "kind": "fault", "start": 500, "end": T - 1}], None, 3.0,
                              "bench", sample_period_s=6.0)


def _median(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _setup(kind: str, folder: Path):
    """(model, describe, recordings) for two 1000-step runs of the plant; the model has the default size."""
    from plants.recording import read_many

    if kind == "cstr":
        from plants.reactor import campaign, simulate

        campaign.run_campaign(simulate.ReactorCampaign(steps=1000), folder, runs=2, seed=1)
    else:
        from plants.mujoco import plants as mujoco_plants

        mujoco_plants.run_campaign("dmc:walker-walk", folder, runs=2, steps=1000, seed=1)
    ds = load([folder], DataConfig(), seq=64, cache=False)
    model = build_model(RunConfig(), ds, "cpu").eval()
    return model, ds.describe(), read_many([folder], cache=False)[:1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", action="store_true")
    from worldmodel import results

    results.add_flag(p)
    args = p.parse_args()
    torch.manual_seed(0)
    cfg = rollout.RolloutConfig()
    figures = {}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.rrd"
        run = synthetic(cfg=cfg)
        figures["write_20ch_s"] = _median(lambda: writer.write_rollouts(out, [run], {"command": "bench"}, cfg),
                                          args.repeats)
        figures["write_20ch_mb"] = round(os.path.getsize(out) / 1e6, 2)
        for kind in ("cstr", "walker"):
            model, describe, recs = _setup(kind, Path(tmp) / kind)
            arrays = [rollout.run_arrays(r, describe) for r in recs]

            def whole():
                results, _ = rollout.run_rollouts(model, describe, recs, cfg, 1.0, "bench")
                writer.write_rollouts(out, results, {"command": "bench"}, cfg)

            figures[f"rollout_{kind}_s"] = _median(whole, args.repeats)
            figures[f"rollout_{kind}_columns"] = int(arrays[0][0].shape[1])
    figures = {k: round(v, 3) if isinstance(v, float) else v for k, v in figures.items()}
    if args.results:
        rows = [["write 1000 steps x 20 channels, K 16, every 10, H 20 (synthetic arrays)",
                 f"{figures['write_20ch_s']:.2f} s", f"{figures['write_20ch_mb']} MB"]]
        rows += [[f"whole rollout, {kind} 1000 steps ({figures[f'rollout_{kind}_columns']} observation columns), "
                  "default flags and model size", f"{figures[f'rollout_{kind}_s']:.2f} s", ""]
                 for kind in ("cstr", "walker")]
        body = (f"Medians of {args.repeats} (torch threads {torch.get_num_threads()}), target <= {TARGET_S:g} s.\n\n"
                + results.table(["what", "time", "file"], rows))
        path = results.write_section("rollout-speed", body, args.results)
        if not args.json:
            print(f"wrote section rollout-speed of {path}")
    if args.json:
        print(json.dumps({**figures, "target_s": TARGET_S, "threads": torch.get_num_threads()}))
        return
    print(f"medians of {args.repeats} (torch threads {torch.get_num_threads()}), target <= {TARGET_S:g} s")
    print(f"  write 1000 steps x 20 channels, K 16, every 10, H 20: {figures['write_20ch_s']:.2f} s "
          f"({figures['write_20ch_mb']} MB)")
    for kind in ("cstr", "walker"):
        print(f"  rollout {kind} 1000 steps ({figures[f'rollout_{kind}_columns']} observation columns), default "
              f"flags and model size: {figures[f'rollout_{kind}_s']:.2f} s")


if __name__ == "__main__":
    main()
