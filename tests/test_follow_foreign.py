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

from plants.recording.foreign.follow import ForeignFollower
from plants.recording.foreign.resample import AGE, Source, read_source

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
    if not stream.ended:  # a file without its footer: the writer stopped, the monitor stops waiting
        stream.end()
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


def test_a_tail_cut_mid_record_aligns_as_the_truncated_file(tmp_path):
    done, cut = tmp_path / "done.mcap", tmp_path / "cut.mcap"
    write_growing(done, messages(5))
    data = done.read_bytes()
    cut.write_bytes(data[:len(data) * 2 // 3 + 7])  # the writer stopped inside a chunk
    expected = as_file_mode(cut)
    got = follow_all(tmp_path / "grow.mcap", grow_by_bytes(cut, tmp_path / "grow.mcap", 1500))
    assert len(got) == len(expected) == 1 and len(got[0]["t_ns"]) > 100
    for key in expected[0]:
        np.testing.assert_array_equal(got[0][key], expected[0][key], err_msg=key)


def test_a_damaged_chunk_is_reported_and_the_stream_goes_on(tmp_path):
    done, bad = tmp_path / "done.mcap", tmp_path / "bad.mcap"
    write_growing(done, messages(6))
    data = bytearray(done.read_bytes())
    pos, chunks = 8, []
    while data[pos] != 0x0F:  # top-level records up to the data end: where the chunks (opcode 6) are
        length = int.from_bytes(data[pos + 1:pos + 9], "little")
        chunks += [(pos, length)] if data[pos] == 0x06 else []
        pos += 9 + length
    at, length = chunks[len(chunks) // 2]
    data[at + 9 + length - 40] ^= 0xFF  # inside the chunk's last message: its CRC no longer matches
    bad.write_bytes(bytes(data))
    stream = ForeignFollower(tmp_path / "grow.mcap", SOURCE)  # damaged="skip", as the monitor follows
    problems, ticks = [], 0
    for _ in grow_by_bytes(bad, tmp_path / "grow.mcap", 2500):
        stream.read()
        problems += stream.take_problems()
        ticks += sum(len(p.ticks) for k in range(stream.started) for p in stream.take(k))
    assert stream.ended and len(problems) == 1 and "damaged chunk" in problems[0], problems
    assert stream.started == 2 and ticks > 250  # the lost chunk is a gap: a second segment after it
    stream.close()


def test_a_bag_with_only_one_of_the_chosen_topics_gives_no_ticks(tmp_path):
    done = tmp_path / "done.mcap"
    write_growing(done, [m for m in messages(4) if m[1] == "/joint_states"])
    stream = ForeignFollower(tmp_path / "grow.mcap", SOURCE, damaged="error")
    for _ in grow_by_bytes(done, tmp_path / "grow.mcap", 2000):
        stream.read()
        assert stream.started == 0 and not stream.take(0)
    assert stream.ended and "no message of /cmd arrived" in stream.why_unscored()
    stream.close()


# --- the command, on a bag being recorded ------------------------------------------------------------------------

def _command() -> list[str]:
    from conftest import BIN

    exe = BIN / "worldmodel"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "worldmodel.cli"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny model trained by field path on three finished rosbags bags (its calibration made and stored by a
    file-mode monitoring of two finished bags: one whole, one with a gap)."""
    root = tmp_path_factory.mktemp("follow-foreign")
    for i in range(3):
        write_rosbags(root / "bags" / f"episode-{i}", seed=i)
    env = {"WORLDMODEL_CACHE": str(root / "cache")}
    res = worldmodel("train", root / "bags", "--out", root / "run", "--obs", *OBS, "--action", *ACTION, "--rate", "50",
                     "--validation-fraction", "0.34", *TINY, env=env)
    assert res.returncode == 0, res.stderr
    write_growing(root / "whole.mcap", messages(7))
    write_growing(root / "gapped.mcap", messages(8, skip=(2.0, 2.5)))
    res = worldmodel("monitor", root / "run", root / "whole.mcap", root / "gapped.mcap", "--out", root / "file",
                     "--calibration-data", root / "bags", "--false-alarm-rate", "0.01", "--quiet", env=env)
    assert res.returncode == 0, res.stderr
    return root, env


def follow_while_writing(root: Path, env: dict, out: Path, msgs, name: str = "live", wait_for: str | None = None,
                         idle: float = 20.0):
    """``monitor --follow`` on ``out.parent/NAME.mcap`` while a thread writes ``msgs`` into it (waiting, after
    the first quarter, until ``out/WAIT_FOR`` exists). Returns (the process's result, the scores CSVs seen in
    ``out`` while the file was growing)."""
    live = out.parent / f"{name}.mcap"
    seen: set[str] = set()
    started = (lambda: (out / wait_for).exists()) if wait_for else None
    writer = threading.Thread(target=write_growing, args=(live, msgs),
                              kwargs={"pause": 0.05, "every": 10, "started": started})
    proc = subprocess.Popen(_command() + ["monitor", str(root / "run"), str(live), "--follow", "--out", str(out),
                                          "--poll-seconds", "0.1", "--idle-timeout", str(idle), "--quiet"],
                            env={**os.environ, **env}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        writer.start()
        while writer.is_alive():
            if out.is_dir():
                seen |= {p.name for p in out.glob("*.scores.csv")}
            time.sleep(0.05)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        writer.join()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr), seen


def rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def assert_same_scores(followed: Path, whole: Path) -> None:
    a, b = rows(followed), rows(whole)
    assert len(a) == len(b) > 50
    for key in ("step", "flag"):
        assert [r[key] for r in a] == [r[key] for r in b]
    for key in ("t_s", "threshold"):
        assert [r[key] for r in a] == [r[key] for r in b], key
    for key in ("kl", "score", "smoothed"):  # equal up to float32 rounding: other batches, the same filter
        np.testing.assert_allclose([float(r[key]) for r in a], [float(r[key]) for r in b], rtol=1e-4, atol=1e-4,
                                   err_msg=key)


def test_follow_scores_a_growing_bag_as_the_finished_one(trained, tmp_path):
    root, env = trained
    out = tmp_path / "mon"
    res, seen = follow_while_writing(root, env, out, messages(7), wait_for="live.scores.csv")
    assert res.returncode == 0, res.stderr
    assert "live.scores.csv" in seen  # scored while it grew
    assert_same_scores(out / "live.scores.csv", root / "file" / "whole.scores.csv")
    report = json.loads((out / "alarms.json").read_text())
    (run,) = report["runs"]
    whole = json.loads((root / "file" / "alarms.json").read_text())["runs"][0]
    assert run["finished"] and run["steps"] == whole["steps"]
    assert not [e for e in run["events"] if e["kind"] == "truncated"], run["events"]
    assert f"live: {run['steps']} steps" in res.stdout


def test_follow_a_bag_with_a_gap_gives_the_file_modes_segments(trained, tmp_path):
    root, env = trained
    out = tmp_path / "mon"
    res, seen = follow_while_writing(root, env, out, messages(8, skip=(2.0, 2.5)), wait_for="live.scores.csv")
    assert res.returncode == 0, res.stderr
    for k in (1, 2):
        assert_same_scores(out / f"live-segment-{k}.scores.csv", root / "file" / f"gapped-segment-{k}.scores.csv")
    assert not (out / "live.scores.csv").exists()  # renamed when the second segment began
    report = json.loads((out / "alarms.json").read_text())
    assert [r["name"] for r in report["runs"]] == ["live-segment-1", "live-segment-2"]
    assert [line.split(":")[0] for line in res.stdout.splitlines()[:2]] == ["live-segment-1", "live-segment-2"]
    assert all(r["finished"] for r in report["runs"])


def test_follow_waits_for_every_chosen_topic(trained, tmp_path):
    root, env = trained
    out = tmp_path / "mon"
    res, seen = follow_while_writing(root, env, out, [m for m in messages(9) if m[1] == "/joint_states"])
    assert not seen  # no step scored, not even a CSV begun, while only /joint_states came
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert "no message of /cmd arrived" in lines[0] and "not one step could be scored" in lines[0]


def test_a_segments_scores_are_not_replaced_without_overwrite(trained, tmp_path):
    """An earlier monitoring of a file with a gap left only <run>-segment-K.scores.csv (no <run>.scores.csv):
    monitoring it again into the same folder must refuse, not replace them."""
    root, env = trained
    out = tmp_path / "mon"
    out.mkdir()
    earlier = out / "gapped-segment-2.scores.csv"
    earlier.write_text("step,t_s\n")
    res = worldmodel("monitor", root / "run", root / "gapped.mcap", "--out", out, "--quiet", env=env)
    assert res.returncode == 1 and "gapped-segment-2.scores.csv exists" in res.stderr, res.stderr
    assert earlier.read_text() == "step,t_s\n" and not (out / "alarms.json").exists()
