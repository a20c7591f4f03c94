"""A ROS 2-style bag whose recorder died: several complete zstd chunks written by the plain ``mcap`` writer, the
file cut at 60 %. Every command that reads it by field path (train, evaluate, rollout, whatif, monitor) says so:
the file, what was recovered, what is lost; and uses what was recovered."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from mcap.writer import CompressionType, Writer

from plants.recording.foreign.resample import read_source

from conftest import worldmodel
from test_follow_foreign import ACTION, OBS, SOURCE, STORE, TINY, TYPES, messages, write_rosbags


def write_cut_bag(path, seed: int, seconds: float = 8.0, keep: float = 0.6):
    """A bag of ``seconds`` written with 4 KiB zstd chunks by the mcap writer (ros2 profile), then cut to ``keep``
    of its bytes, as a recorder killed mid-write leaves it. Returns the number of whole chunks left."""
    tmp = path.with_suffix(".whole")
    with open(tmp, "wb") as f:
        w = Writer(f, chunk_size=4096, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="another-recorder")
        ids = {}
        for topic, ty in TYPES.items():
            text, _ = STORE.generate_msgdef(ty, ros_version=2)
            ids[topic] = w.register_channel(topic, "cdr", w.register_schema(ty, "ros2msg", text.encode()))
        for n, (t, topic, data) in enumerate(messages(seed, seconds)):
            w.add_message(ids[topic], log_time=t, data=data, publish_time=t, sequence=n)
        w.finish()
    data = tmp.read_bytes()
    tmp.unlink()
    cut = data[:int(keep * len(data))]
    path.write_bytes(cut)
    return cut.count(b"zstd")  # each chunk record names its compression


@pytest.fixture(scope="module")
def partial(tmp_path_factory):
    root = tmp_path_factory.mktemp("partial")
    for i in range(3):
        write_rosbags(root / "bags" / f"episode-{i}", seed=i)
    chunks = write_cut_bag(root / "bags" / "cut.mcap", seed=5)
    env = {"WORLDMODEL_CACHE": str(root / "cache")}
    res = worldmodel("train", root / "bags", "--out", root / "run", "--obs", *OBS, "--action", *ACTION, "--rate", "50",
                     "--validation-fraction", "0.5", *TINY, env=env)
    return root, env, chunks, res


def _warned(stderr: str, command: str, path) -> str:
    lines = [line for line in stderr.splitlines() if line.startswith(f"worldmodel {command}: warning: {path}")]
    assert len(lines) == 1, stderr
    return lines[0]


def test_the_cut_bag_reads_up_to_its_last_complete_chunk(partial):
    root, _, chunks, _ = partial
    assert chunks >= 3  # several whole chunks survive the cut
    (rec,) = read_source(root / "bags" / "cut.mcap", SOURCE)
    assert rec.truncated and len(rec.warnings) == 1
    seconds = len(rec.channel("/joint_states").t_ns) / 50.0
    assert 2.0 < seconds < 6.0  # 60 % of the 8 s bag's bytes, not all of it and not nothing
    assert "is truncated (incomplete write); recovered the complete messages up to" in rec.warnings[0]
    assert "/joint_states" in rec.warnings[0] and "/cmd" in rec.warnings[0] and "is lost" in rec.warnings[0]


def test_train_warns_and_uses_what_was_recovered(partial):
    root, env, _, res = partial
    assert res.returncode == 0, res.stderr
    line = _warned(res.stderr, "train", root / "bags" / "cut.mcap")
    assert "recovered the complete messages up to" in line
    runs = re.search(r"training on (\d+) runs .*, validating on (\d+);", res.stdout)
    assert runs and int(runs[1]) + int(runs[2]) == 4, res.stdout  # the cut bag is one of them


def test_evaluate_rollout_whatif_and_monitor_warn(partial, tmp_path):
    root, env, _, res = partial
    assert res.returncode == 0, res.stderr
    cut = root / "bags" / "cut.mcap"
    ev = worldmodel("evaluate", root / "run", root / "bags", "--out", tmp_path / "ev", "--context", "8", "--horizon",
                    "8", "--samples", "2", "--min-runs", "1", "--quiet", env=env)
    assert ev.returncode == 0, ev.stderr
    _warned(ev.stderr, "evaluate", cut)
    ro = worldmodel("rollout", root / "run", cut, "--out", tmp_path / "ro.rrd", "--horizon", "8", "--samples", "2",
                    "--every", "8", "--context", "8", "--threshold", "5", "--quiet", env=env)
    assert ro.returncode == 0, ro.stderr
    _warned(ro.stderr, "rollout", cut)
    wi = worldmodel("whatif", root / "run", cut, "--out", tmp_path / "wi.rrd", "--at", "40", "--horizon", "8",
                    "--samples", "2", "--quiet", env=env)
    assert wi.returncode == 0, wi.stderr
    _warned(wi.stderr, "whatif", cut)
    mo = worldmodel("monitor", root / "run", cut, "--out", tmp_path / "mo", "--calibration-data", root / "bags",
                    "--false-alarm-rate", "0.05", "--quiet", env=env)
    assert mo.returncode == 0, mo.stderr
    _warned(mo.stderr, "monitor", cut)  # the calibration data hold it too
    (run,) = json.loads((tmp_path / "mo" / "alarms.json").read_text())["runs"]
    events = [e for e in run["events"] if e["kind"] == "truncated"]
    assert len(events) == 1 and events[0]["message"].startswith(f"{cut} is truncated"), run["events"]
    assert np.isfinite(run["steps"]) and run["steps"] > 50
