"""``worldmodel monitor --follow`` on a ROS 2 bag that is still being recorded, for a model trained by field path.

The training bags are written whole by ``rosbags`` (its ROS 2 bag writer, MCAP storage); the bag that grows while
the monitor follows it is written message by message, with small chunks flushed as they fill, by the plain
``mcap`` writer with ``ros2msg`` schemas and CDR payloads from rosbags' typestore (rosbags' own writer keeps
1 MiB chunks in memory until its bag is closed). The plant is a damped pendulum (``sensor_msgs/JointState`` with
header stamps at 50 Hz, a ``std_msgs/Float64MultiArray`` torque command at 20 Hz).
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import CompressionType, Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as BagWriter
from rosbags.typesys import Stores, get_typestore

from plants.recording.follow_foreign import ForeignFollower
from plants.recording.resample import AGE, Source, read_source

from conftest import worldmodel

STORE = get_typestore(Stores.ROS2_HUMBLE)
JointState = STORE.types["sensor_msgs/msg/JointState"]
Header = STORE.types["std_msgs/msg/Header"]
Time = STORE.types["builtin_interfaces/msg/Time"]
Float64MultiArray = STORE.types["std_msgs/msg/Float64MultiArray"]
MultiArrayLayout = STORE.types["std_msgs/msg/MultiArrayLayout"]
EPOCH_NS = 1_765_000_000 * 10**9
OBS = ["/joint_states.position", "/joint_states.velocity"]
ACTION = ["/cmd.data"]
SOURCE = Source(tuple(OBS), tuple(ACTION), 50.0)
TINY = ["--steps", "4", "--batch", "2", "--seq", "16", "--deter", "16", "--hidden", "16", "--stoch", "4",
        "--classes", "4", "--warmup", "1", "--validate-every", "4", "--context", "8", "--quiet"]


def messages(seed: int, seconds: float = 6.0, skip: tuple[float, float] | None = None):
    """A damped pendulum driven by a torque that changes every 0.25 s, as (log time ns, topic, CDR bytes) in log
    time order: joint states at 50 Hz (header stamps with 2 ms jitter, logged 1 ms later), commands at 20 Hz.
    ``skip``: the joint states are silent from ``skip[0]`` to ``skip[1]`` s (a gap)."""
    rng = np.random.default_rng(seed)
    theta, omega, dt = rng.uniform(-1, 1), 0.0, 0.002
    levels = rng.uniform(-2, 2, int(seconds / 0.25) + 1)
    out, t = [], 0.0
    for k in range(int(seconds / dt)):
        t = k * dt
        u = levels[int(t / 0.25)]
        if k % 25 == 0:  # 20 Hz
            data = STORE.serialize_cdr(Float64MultiArray(MultiArrayLayout([], 0), np.array([u])),
                                       Float64MultiArray.__msgtype__)
            out.append((EPOCH_NS + k * 2_000_000, "/cmd", bytes(data)))
        if k % 10 == 5 and not (skip and skip[0] <= t < skip[1]):  # 50 Hz
            stamp = EPOCH_NS + k * 2_000_000 + int(rng.uniform(-2e6, 2e6))
            msg = JointState(Header(Time(stamp // 10**9, stamp % 10**9), "world"), ["hinge"], np.array([theta]),
                             np.array([omega]), np.zeros(0))
            out.append((stamp + 1_000_000, "/joint_states", bytes(STORE.serialize_cdr(msg, JointState.__msgtype__))))
        omega += dt * (-9.81 * np.sin(theta) - 0.3 * omega + u)
        theta += dt * omega
    return sorted(out, key=lambda m: m[0])


TYPES = {"/joint_states": JointState.__msgtype__, "/cmd": Float64MultiArray.__msgtype__}


def write_rosbags(folder: Path, seed: int) -> Path:
    """One episode as a ROS 2 bag written by rosbags; returns its MCAP file."""
    with BagWriter(folder, version=9, storage_plugin=StoragePlugin.MCAP) as bag:
        conns = {t: bag.add_connection(t, ty, typestore=STORE) for t, ty in TYPES.items()}
        for t, topic, data in messages(seed):
            bag.write(conns[topic], t, data)
    return next(folder.glob("*.mcap"))


def write_growing(path: Path, msgs, pause: float = 0.0, every: int = 20, started=None, chunk_size: int = 2048):
    """``msgs`` written to ``path`` with the plain mcap writer (ros2msg schemas, CDR), chunks of ``chunk_size``
    bytes reaching the file as they fill; a ``pause`` after every ``every`` messages, and after the first quarter
    a wait for ``started()`` (the monitor is following)."""
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=CompressionType.NONE)
        w.start(profile="ros2", library="test-growing")
        ids = {}
        for topic, ty in TYPES.items():
            text, _ = STORE.generate_msgdef(ty, ros_version=2)
            ids[topic] = w.register_channel(topic, "cdr", w.register_schema(ty, "ros2msg", text.encode()))
        for n, (t, topic, data) in enumerate(msgs):
            w.add_message(ids[topic], log_time=t, data=data, publish_time=t, sequence=n)
            f.flush()  # a chunk that filled is in the file now
            if started is not None and n == len(msgs) // 4:
                deadline = time.monotonic() + 60
                while not started() and time.monotonic() < deadline:
                    time.sleep(0.05)
            if pause and n % every == every - 1:
                time.sleep(pause)
        w.finish()
        f.flush()


def grow_by_bytes(src: Path, dst: Path, step: int):
    """Copy ``src`` to ``dst`` ``step`` bytes at a time (a writer whose tail is mid-record at every poll)."""
    data = src.read_bytes()
    for end in range(step, len(data) + step, step):
        with open(dst, "ab") as f:
            f.write(data[end - step:end])
        yield end >= len(data)


def follow_all(path: Path, grow) -> list[dict]:
    """Every segment of a ForeignFollower on ``path`` while ``grow`` grows it: per segment ticks and samples."""
    stream, segs = ForeignFollower(path, SOURCE, damaged="error"), {}
    for _ in grow:
        stream.read()
        for k in range(stream.started):
            for p in stream.take(k):
                segs.setdefault(k, []).append(p)
    stream.read()
    assert stream.ended and stream.alignment.closed == stream.started
    out = []
    for k in sorted(segs):
        ticks = np.concatenate([p.ticks for p in segs[k]])
        out.append({"t_ns": ticks - stream.alignment.origin,
                    **{f"{t}.{c}": np.concatenate([p.values[t][c] for p in segs[k]]) for t in segs[k][0].values
                       for c in segs[k][0].values[t]},
                    **{f"{t} age": np.concatenate([p.ages[t] for p in segs[k]]) for t in segs[k][0].values}})
    stream.close()
    return out


def as_file_mode(path: Path) -> list[dict]:
    out = []
    for rec in read_source(path, SOURCE):
        got = {"t_ns": np.asarray(rec.channel("/cmd").t_ns)}
        for t, c in rec.channels.items():
            for f in c.spec.fields:
                v = np.asarray(c.data[f.name]).reshape(len(c.t_ns), -1)
                for j in range(v.shape[1]):
                    got[f"{t}.{f.name}[{j}]" if f.shape else f"{t}.{f.name}"] = v[:, j]
            got[f"{t} age"] = np.asarray(c.data[AGE])
        out.append(got)
    return out


@pytest.mark.parametrize("skip", [None, (2.0, 2.5)], ids=["whole", "gap"])
def test_following_a_growing_bag_aligns_as_the_finished_file(tmp_path, skip):
    done = tmp_path / "done.mcap"
    write_growing(done, messages(3, skip=skip))
    expected = as_file_mode(done)
    assert len(expected) == (2 if skip else 1)
    got = follow_all(tmp_path / "grow.mcap", grow_by_bytes(done, tmp_path / "grow.mcap", 3001))
    assert len(got) == len(expected)
    for g, e in zip(got, expected):
        assert set(g) == set(e)
        for key in e:
            np.testing.assert_array_equal(g[key], e[key], err_msg=key)
