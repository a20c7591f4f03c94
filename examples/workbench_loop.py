"""The workbench loop end to end: simulate reactor runs, train a small world model, then let it decide which
candidate experiments need the real plant.

    python examples/workbench_loop.py [--out recordings/workbench] [--seed 0] [--train-steps 800] [--results [FILE]]

1. simulates 24 training runs and 6 held-out runs (mixed coolant policies, no faults) into OUT/data, OUT/heldout
2. trains a small RSSM on the training runs into OUT/model
3. runs ``worldmodel explore`` on 24 candidate coolant schedules (prbs, sine and constant steps in turn) from a
   quiet start, the threshold calibrated on windows of the held-out runs, into OUT/explore; then the same
   candidates and threshold from the most violent held-out run (--reference), into OUT/explore-hot

and prints both reports (real runs against always-real, the accepted prediction error) and where the files went.
Replaces its own earlier output. ``--results`` writes both reports' figures into docs/results.md.
"""

import argparse
import json
import os
import shutil
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # small models: more threads only spin

from plants.reactor import campaign, sensors, simulate  # noqa: E402
from plants.recording import read  # noqa: E402
from worldmodel.cli import main  # noqa: E402
from worldmodel.config import DataConfig, ModelConfig, RunConfig, TrainConfig  # noqa: E402
from worldmodel.data.loader import load  # noqa: E402
from worldmodel.training.trainer import train  # noqa: E402


def main_example() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("recordings/workbench"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-steps", type=int, default=800)
    ap.add_argument("--candidates", type=int, default=24)
    ap.add_argument("--horizon", type=int, default=20, help="experiment length, samples of 0.1 min")
    from worldmodel.results import add_flag, table, write_section

    add_flag(ap)
    args = ap.parse_args()
    started = time.perf_counter()

    plant = simulate.ReactorCampaign(steps=400, sensors=sensors.SensorConfig(n_wavelengths=64))
    print(f"[1/3] simulating 24 + 6 reactor runs x {plant.steps} steps into {args.out}/data and {args.out}/heldout")
    campaign.run_campaign(plant, args.out / "data", runs=24, seed=args.seed, overwrite=True)
    campaign.run_campaign(plant, args.out / "heldout", runs=6, seed=args.seed + 1, overwrite=True)

    cfg = RunConfig(ModelConfig(deter=64, hidden=64, stoch=8, classes=8),
                    DataConfig(validation_fraction=0.1),
                    TrainConfig(steps=args.train_steps, batch=16, seq=64, lr=1e-3, warmup=50, seed=args.seed,
                                validate_every=args.train_steps, checkpoint_every=args.train_steps))
    print(f"[2/3] training a small RSSM (deter {cfg.model.deter}, {cfg.model.stoch}x{cfg.model.classes} "
          f"categorical) for {args.train_steps} steps into {args.out}/model")
    if (args.out / "model").exists():
        shutil.rmtree(args.out / "model")
    train(load([args.out / "data"], cfg.data, cfg.train.seq), args.out / "model", cfg)

    ckpt = str(args.out / "model" / "checkpoint.pt")
    common = ["--candidates", str(args.candidates), "--horizon", str(args.horizon), "--policy", "open-loop",
              "--seed", str(args.seed), "--overwrite"]
    quiet = args.out / "explore"
    print(f"[3/3] exploring {args.candidates} candidate experiments of {args.horizon} steps from a quiet start, "
          f"the threshold calibrated on the held-out runs, into {quiet}")
    code = main(["explore", ckpt, "--out", str(quiet), "--calibration-data", str(args.out / "heldout"),
                 "--calibration", "12", *common])
    if code:
        return code
    report = json.loads((quiet / "report.json").read_text())
    # the same threshold from the plant's most violent held-out run: a start the model knows less well
    hottest = max(sorted((args.out / "heldout").glob("run-*.mcap")),
                  key=lambda f: read(f).channel("/cstr/state").data["T_K"].max())
    hot = args.out / "explore-hot"
    print(f"\nthe same threshold, starting from {hottest} (its hottest held-out run), into {hot}")
    code = main(["explore", ckpt, "--out", str(hot), "--reference", str(hottest),
                 "--threshold", repr(report["threshold"]), *common])
    if code:
        return code
    print(f"\ndone in {time.perf_counter() - started:.0f} s. In {quiet} and {hot}: report.json (every decision), "
          "tradeoff.png and tradeoff.json (real runs saved against the error accepted, per threshold), "
          "outcomes.npz (imagined, true and used outcomes), real/ and scoring/ (the recordings of the runs asked "
          "for, and of the accepted ones, simulated afterwards only to score them), start/ (the simulated "
          "context of the quiet start). "
          f"Try: worldmodel info {quiet}/start/run-00000.mcap")
    if args.results:
        def fmt(x):
            return "-" if x is None else f"{x:.4f}"

        rows = []
        for start, folder in (("quiet start", quiet), (f"hottest held-out run ({hottest.name})", hot)):
            r = json.loads((folder / "report.json").read_text())
            rows.append([start, r["threshold"] if isinstance(r["threshold"], str) else f"{r['threshold']:.4g}",
                         f"{r['real_runs_total']} of {r['always_real_runs']}", r["saved_runs"], r["accepted"],
                         fmt(r["accepted_nmse_mean"]), fmt(r["accepted_nmse_max"]), r["accepted_over_tolerance"]])
        body = (f"{args.candidates} open-loop candidates of {args.horizon} steps, a {cfg.model.deter}-wide RSSM "
                f"({cfg.model.stoch} x {cfg.model.classes}) trained {args.train_steps} steps, seed {args.seed}; the "
                "threshold calibrated on windows of the held-out runs from the quiet start and reused from the "
                "hottest one.\n\n"
                + table(["start", "threshold", "real runs (with calibration)", "saved", "accepted",
                         "accepted nMSE mean", "worst", "over tolerance"], rows))
        print(f"wrote section workbench-loop of {write_section('workbench-loop', body, args.results)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main_example())
