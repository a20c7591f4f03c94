#!/usr/bin/env python
"""Speed figures for the rigid-body plants (plants.mujoco.plants): what recording costs on top of the physics.

Per plant, each figure the median over --repeats episodes of --steps samples, the three timings interleaved:

1. physics alone: dm_control ``env.step`` with uniform random actions drawn beforehand, from a reset;
2. the same episode through ``simulate_episode`` (policy, physics, per-sample copies into numpy buffers);
3. ``write_episode``: encoding every channel (columnar protobuf, FrameTransforms, SceneUpdate) and writing the
   MCAP file (zstd chunks) at the end;
then the recording overhead per step, (2) - (1) + (3), against the target of at most half the physics step.
The per-sample copy alone (``record``) is also timed in a tight loop, where machine noise matters less.
Last, a small end-to-end campaign with 2 workers.

    python benchmarks/bench_mujoco.py [--plants dmc:cartpole-swingup dmc:cheetah-run] [--steps 1000]
                                      [--repeats 7] [--runs 8] [--json] [--results [FILE]]
    (--results: the table into docs/results.md, section mujoco-recording)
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

from plants.mujoco import plants as mp
from plants.mujoco.recording import write_episode


class Report:
    def __init__(self, as_json: bool):
        self.as_json, self.data = as_json, {"machine": {}, "figures": {}}
        self.shown: dict[str, str] = {}  # key -> the value as printed

    def info(self, key, value) -> None:
        self.data["machine"][key] = value
        if not self.as_json:
            print(f"{key:<10} {value}", flush=True)

    def add(self, key, label, value, unit, fmt="{:,.3g}", target=None, detail="") -> None:
        self.shown[key] = fmt.format(value)
        ok = None if target is None else value <= target
        self.data["figures"][key] = {"label": label, "value": value, "unit": unit, "target": target, "pass": ok,
                                     "detail": detail}
        if not self.as_json:
            tgt = "" if target is None else f"[target <= {target:g}]"
            verdict = "" if ok is None else ("PASS" if ok else "MISS")
            print(f"{label:<60} {fmt.format(value):>9} {unit:<8} {tgt:<16} {verdict:<4} {detail}".rstrip(),
                  flush=True)

    def finish(self) -> None:
        if self.as_json:
            print(json.dumps(self.data, indent=2))

    def markdown(self) -> str:
        """The machine lines and one table row per figure, for docs/results.md."""
        from worldmodel.results import table

        rows = [[f["label"], f"{self.shown[key]} {f['unit']}".strip(),
                 "" if f["target"] is None else f"<= {f['target']:g}",
                 "" if f["pass"] is None else ("PASS" if f["pass"] else "MISS"), f["detail"]]
                for key, f in self.data["figures"].items()]
        info = "".join(f"- {k}: {v}\n" for k, v in self.data["machine"].items())
        return info + "\n" + table(["what", "figure", "target", "", "detail"], rows)


def recording_versions() -> dict[str, str]:
    """The versions a MuJoCo recording's metadata holds (as plants.mujoco.plants.run_campaign writes them)."""
    from plants.reactor.recording import versions

    return versions("mujoco", "dm_control", "gymnasium", "mcap", "protobuf")


def bench_plant(rep: Report, plant: str, steps: int, repeats: int, folder: Path) -> None:
    sim = mp.make_sim(plant, mp.EpisodeConfig(steps))
    env, n = sim.env, steps - 1
    versions = recording_versions()
    physics, simulate, write, sizes = [], [], [], []
    for r in range(repeats + 1):  # the first round warms caches and is dropped
        actions = np.random.default_rng(r).uniform(sim.action_space.minimum, sim.action_space.maximum,
                                                   size=(steps, sim.action_space.size))
        env.task.random.seed(r)
        env.reset()
        t = time.perf_counter()
        for k in range(n):
            env.step(actions[k])
        t_phys = time.perf_counter() - t
        t = time.perf_counter()
        ep = mp.simulate_episode(sim, r, 0)
        t_sim = time.perf_counter() - t
        path = folder / f"{plant.replace(':', '_')}-{r}.mcap"
        t = time.perf_counter()
        write_episode(sim, ep, path, 0, repeats, versions)
        t_write = time.perf_counter() - t
        if r:
            physics.append(t_phys / n)
            simulate.append(t_sim / n)
            write.append(t_write / n)
            sizes.append(path.stat().st_size)
    sim.bind(sim.buffers(1000))
    t = time.perf_counter()
    for k in range(1000):
        sim.record(k)
    t_record = (time.perf_counter() - t) / 1000

    us = 1e6
    p, s, w = (statistics.median(x) * us for x in (physics, simulate, write))
    overhead = max(s - p, 0.0) + w
    rep.add(f"{plant}/physics", f"{plant}: env.step alone", p, "us/step",
            detail=f"control step {sim.dt * 1e3:g} ms; spread {min(physics) * us:.0f}-{max(physics) * us:.0f}")
    rep.add(f"{plant}/simulate", f"{plant}: simulate_episode (policy, step, buffers)", s, "us/step",
            detail=f"difference to env.step {s - p:+.1f} us (noise included)")
    rep.add(f"{plant}/record", f"{plant}: per-sample copy alone (record)", t_record * us, "us/step")
    rep.add(f"{plant}/write", f"{plant}: encode and write the file at the end", w, "us/step",
            detail=f"{statistics.median(sizes) / steps:.0f} bytes/step on disk")
    rep.add(f"{plant}/overhead", f"{plant}: recording overhead / physics step", overhead / p, "x",
            fmt="{:.2f}", target=0.5, detail=f"{overhead:.1f} us per step")
    rep.add(f"{plant}/overhead_direct", f"{plant}: (record + write) / physics step", (t_record * us + w) / p, "x",
            fmt="{:.2f}", target=0.5, detail=f"{t_record * us + w:.1f} us per step, without the noisy difference")


def bench_mcap_floor(rep: Report, messages: int = 20000) -> None:
    """What the mcap library's Writer.add_message costs per message, whatever the plant (zstd chunks)."""
    import io

    from mcap.writer import CompressionType, Writer

    w = Writer(io.BytesIO(), chunk_size=64 * 1024, compression=CompressionType.ZSTD)
    w.start()
    cid = w.register_channel("/x", "protobuf", w.register_schema("x.X", "protobuf", b""))
    data = bytes(150)
    t = time.perf_counter()
    for k in range(messages):
        w.add_message(cid, k, data, k, k)
    w.finish()
    per = (time.perf_counter() - t) / messages * 1e6
    rep.add("mcap_add_message", "mcap Writer.add_message alone (150-byte message)", per, "us/msg",
            detail=f"x 5 channels per sample (/obs /action /reward /physics /tf) = {5 * per:.1f} us per step")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", nargs="+", default=["dmc:cartpole-swingup", "dmc:cheetah-run", "dmc:walker-walk"])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--runs", type=int, default=8, help="episodes of the end-to-end campaign (0: skip)")
    ap.add_argument("--json", action="store_true")
    from worldmodel import results

    results.add_flag(ap)
    args = ap.parse_args(argv)
    rep = Report(args.json)
    rep.info("machine", f"{results.cpu_model()}, {os.cpu_count()} cores, "
                        f"Python {platform.python_version()}")
    rep.info("versions", ", ".join(f"{k} {v}" for k, v in recording_versions().items() if k != "python"))
    rep.info("episodes", f"{args.steps} samples, median of {args.repeats}")
    folder = Path(tempfile.mkdtemp(prefix="bench_mujoco_"))
    try:
        bench_mcap_floor(rep)
        for plant in args.plants:
            bench_plant(rep, plant, args.steps, args.repeats, folder)
        if args.runs:
            out = folder / "campaign"
            t = time.perf_counter()
            mp.run_campaign(args.plants[0], out, runs=args.runs, steps=args.steps, seed=0, workers=2)
            dt = time.perf_counter() - t
            mb = sum(f.stat().st_size for f in out.iterdir()) / 1e6
            rep.add("campaign", f"run_campaign {args.plants[0]}, {args.runs} x {args.steps}, 2 workers", dt, "s",
                    detail=f"{args.runs * args.steps / dt:,.0f} samples/s incl. start-up, {mb:.1f} MB")
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    rep.finish()
    if args.results:
        path = results.write_section("mujoco-recording", rep.markdown(), args.results)
        if not args.json:
            print(f"wrote section mujoco-recording of {path}")


if __name__ == "__main__":
    main()
