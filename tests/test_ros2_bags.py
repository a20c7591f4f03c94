"""ROS 2 bags written by rosbags (an independent writer) from real dm_control episodes: examples/ros2_bag.py end
to end (info, train, evaluate and rollout on the bags), and the model trained on the bags is the model trained on
the same episodes in this project's own format, tensor by tensor."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from plants.recording import decode, list_topics, read
from worldmodel import checkpoint

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def test_a_model_trained_on_ros2_bags_equals_one_trained_on_our_own_files(tmp_path):
    out = tmp_path / "ros2"
    env = {**os.environ, "WORLDMODEL_CACHE": str(tmp_path / "cache")}
    res = subprocess.run([sys.executable, str(EXAMPLES / "ros2_bag.py"), "--out", str(out), "--runs", "6",
                          "--steps", "120", "--train-steps", "12"], capture_output=True, text=True, env=env,
                         timeout=600)
    assert res.returncode == 0, res.stderr
    assert "/joint_states" in res.stdout and "--obs /joint_states.position" in res.stdout  # info's listing
    bags = sorted(out.glob("bags/run-*/*.mcap"))
    assert len(bags) == 6
    topics = {t.topic: t for t in list_topics(bags[0])}
    assert topics["/joint_states"].schema_encoding == "ros2msg" and topics["/joint_states"].has_header_stamp
    assert topics["/joint_states"].messages == 120 and topics["/cart/command"].messages < 120  # its own rate
    # the bag holds the recording's samples: joint states exactly, commands where they change
    own = read(out / "own" / "run-00000.mcap")
    got = decode(bags[0], {"/joint_states": ["position"], "/cart/command": ["data"]})
    assert np.array_equal(got["/joint_states"].columns["position[1]"], own.channel("/physics").data["qpos"][:, 1])
    force = own.channel("/action").data["action"][:, 0]
    cmd = got["/cart/command"]
    held = cmd.columns["data[0]"][np.searchsorted(cmd.t_ns - cmd.t_ns[0], own.channel("/action").t_ns,
                                                  side="right") - 1]  # the last command at or before each step
    assert np.array_equal(held, force)
    # the same data, the same seed: the same weights, whichever file format carried the samples
    bag, ours = (checkpoint.load(out / f"model-{k}" / "checkpoint.pt") for k in ("bag", "own"))
    assert bag["step"] == ours["step"] == 12
    assert bag["config"]["data"]["obs"] != ours["config"]["data"]["obs"]  # field paths of each file kind
    assert len(bag["model"]) == len(ours["model"])
    for (name, a), b in zip(bag["model"].items(), ours["model"].values()):
        assert torch.equal(a, b), name
    assert (out / "report-bag" / "metrics.json").is_file() and (out / "rollout.rrd").stat().st_size > 0
