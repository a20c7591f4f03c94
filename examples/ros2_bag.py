"""Train on a ROS 2 bag: a robot's joint states and commands at their own rates, no worldmodel metadata.

    python examples/ros2_bag.py [--out recordings/ros2-cartpole] [--runs 12] [--steps 300] [--train-steps 600]

A cartpole (dm_control's cartpole-swingup, real MuJoCo physics) is driven by a controller that sends a new force
command every fourth control step, as a slower planner would. Each episode is written as a ROS 2 bag by ``rosbags``
(an independent ROS 2 bag writer; MCAP storage, ``ros2msg`` schemas, CDR messages): ``/joint_states``
(``sensor_msgs/msg/JointState``: the cart slider's and the pole hinge's position and velocity, with
``header.stamp``) at 100 Hz and ``/cart/command`` (``std_msgs/msg/Float64MultiArray``) at 25 Hz, published
when the command changes. Then ``worldmodel info`` lists the bag's topics and field paths, ``train`` aligns the two
topics to one 100 Hz clock (the command held from its stamp) and trains a small model, ``evaluate`` scores it
against persistence and ARX, and ``rollout`` writes real against imagined trajectories to a Rerun file: open it
with ``rerun OUT/rollout.rrd``.

The same episodes in this project's own format (``worldmodel simulate``'s files, read by the same field paths) are
trained on beside it with the same seed: the two models' per-reading errors are printed side by side. They agree
exactly, because the bag holds the same samples (tests/test_ros2_bags.py checks the weights tensor by tensor).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from plants.recording import read

TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)
JointState = TYPESTORE.types["sensor_msgs/msg/JointState"]
Header = TYPESTORE.types["std_msgs/msg/Header"]
Time = TYPESTORE.types["builtin_interfaces/msg/Time"]
Float64MultiArray = TYPESTORE.types["std_msgs/msg/Float64MultiArray"]
MultiArrayLayout = TYPESTORE.types["std_msgs/msg/MultiArrayLayout"]
EPOCH_NS = 1_765_000_000_000_000_000
"""Where the bag's clock starts (a wall-clock time in ns, as a robot's bag has)."""
JOINTS = ["slider", "hinge_1"]
OBS = ["/joint_states.position", "/joint_states.velocity"]
ACTION = ["/cart/command.data"]


def write_bag(run: Path, folder: Path) -> Path:
    """Episode ``run`` (this project's recording) as a ROS 2 bag in ``folder``: joint states at every sample,
    the command where it changes (and at the last sample). Returns the bag's MCAP file."""
    rec = read(run)
    physics, action = rec.channel("/physics"), rec.channel("/action")
    qpos, qvel = physics.data["qpos"].astype(np.float64), physics.data["qvel"].astype(np.float64)
    force = action.data["action"].reshape(len(action), -1).astype(np.float64)
    with Writer(folder, version=9, storage_plugin=StoragePlugin.MCAP) as bag:
        joints = bag.add_connection("/joint_states", JointState.__msgtype__, typestore=TYPESTORE)
        command = bag.add_connection("/cart/command", Float64MultiArray.__msgtype__, typestore=TYPESTORE)
        last = None
        for k in range(len(physics)):
            t = EPOCH_NS + int(physics.t_ns[k])
            msg = JointState(Header(Time(t // 10**9, t % 10**9), "world"), JOINTS, qpos[k], qvel[k],
                             np.zeros(0))
            bag.write(joints, t, TYPESTORE.serialize_cdr(msg, JointState.__msgtype__))
            final = k == len(action) - 1  # the controller is still there at the end: the clock runs to it
            if k < len(action) and (last is None or final or not np.array_equal(force[k], last)):
                t_cmd = EPOCH_NS + int(action.t_ns[k])
                bag.write(command, t_cmd, TYPESTORE.serialize_cdr(
                    Float64MultiArray(MultiArrayLayout([], 0), force[k]), Float64MultiArray.__msgtype__))
                last = force[k]
    return next(folder.glob("*.mcap"))


def worldmodel(*argv) -> str:
    """Run ``worldmodel ARGV`` and return what it printed; its error line and exit on failure."""
    res = subprocess.run([sys.executable, "-m", "worldmodel.cli", *map(str, argv)], capture_output=True, text=True)
    if res.returncode:
        sys.exit(f"worldmodel {argv[0]} failed: {res.stderr.strip()}")
    return res.stdout


def readings(report: Path) -> dict[str, dict[str, list[float]]]:
    """Per reading, the world model's and ARX's normalised MSE at horizons 1/5/20, from an evaluate report."""
    models = json.loads((report / "metrics.json").read_text())["models"]
    out = {}
    for kind in ("world_model", "arx"):
        entry = next(m for m in models.values() if m["kind"] == kind)
        for name, r in entry["readings"].items():
            out.setdefault(name, {})[kind] = [r["nmse"]["mean"][h - 1] for h in (1, 5, 20)]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("recordings/ros2-cartpole"))
    ap.add_argument("--runs", type=int, default=12)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--train-steps", type=int, default=600)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    own, bags = a.out / "own", a.out / "bags"
    worldmodel("simulate", "dmc:cartpole-swingup", "--runs", a.runs, "--steps", a.steps, "--policy", "repeat",
               "--seed", a.seed, "--out", own, "--overwrite", "--quiet")
    bags.mkdir(parents=True, exist_ok=True)
    files = []
    for run in sorted(own.glob("run-*.mcap")):
        folder = bags / run.stem
        if folder.exists():
            for f in folder.iterdir():
                f.unlink()
            folder.rmdir()
        files.append(write_bag(run, folder))
    print(f"wrote {len(files)} ROS 2 bags to {bags}")
    print(worldmodel("info", files[0]))
    size = ["--steps", a.train_steps, "--seq", 32, "--batch", 8, "--deter", 64, "--hidden", 64, "--stoch", 8,
            "--classes", 8, "--validation-fraction", 0.25, "--seed", a.seed, "--quiet"]
    sources = {"ROS 2 bag": (files, OBS, ACTION),
               "own format": (sorted(own.glob("run-*.mcap")), ["/physics.qpos", "/physics.qvel"],
                              ["/action.action"])}
    results = {}
    for label, (data, obs, action) in sources.items():
        tag = "bag" if label.startswith("ROS") else "own"
        model, report = a.out / f"model-{tag}", a.out / f"report-{tag}"
        for folder in (model, report):
            for f in sorted(folder.glob("*"), reverse=True) if folder.exists() else []:
                f.unlink()
        worldmodel("train", *data, "--obs", *obs, "--action", *action, "--out", model, *size)
        worldmodel("evaluate", model, *data, "--out", report, "--context", 16, "--horizon", 20, "--samples", 4,
                   "--overwrite", "--quiet")
        results[label] = readings(report)
    worldmodel("rollout", a.out / "model-bag", files[-1], "--out", a.out / "rollout.rrd", "--overwrite", "--quiet")
    print("normalised MSE per reading at horizons 1 / 5 / 20 on the held-out runs:")
    fmt = lambda values: " / ".join(f"{v:.4f}" for v in values)  # noqa: E731
    for (name, bag), own_reading in zip(results["ROS 2 bag"].items(), results["own format"].values()):
        print(f"  {name:<24} trained on the bags {fmt(bag['world_model'])}   on our own files "
              f"{fmt(own_reading['world_model'])}   ARX {fmt(bag['arx'])}")
    print(f"rollout: {a.out / 'rollout.rrd'}  (open with: rerun {a.out / 'rollout.rrd'})")


if __name__ == "__main__":
    main()
