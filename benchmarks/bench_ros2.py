#!/usr/bin/env python
"""Messages per second read from a ROS 2 bag: plants.recording.foreign.decode against rosbags' own reader.

Writes a bag with rosbags (MCAP storage): ``sensor_msgs/msg/JointState`` at 100 Hz with 7 joints (header
stamps, names, position, velocity and effort) and ``std_msgs/msg/Float64MultiArray`` commands at 50 Hz, --seconds
of them. Then, --repeats times each, interleaved, the median taken:

1. ``decode``: every numeric field of both topics into float64 columns (header stamps included), each chunk's
   records read and checked, CDR messages of one layout read in batches;
2. rosbags: ``AnyReader`` over the bag, ``deserialize`` of every message, and the same fields gathered into
   numpy arrays (what a user of rosbags writes to get columns).

The two results are compared value for value before any figure is printed.

    python benchmarks/bench_ros2.py [--seconds 1000] [--repeats 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from plants.recording.foreign import decode
from worldmodel import results
from worldmodel.results import cpu_model

JOINTS = 7


def write_bag(folder: Path, seconds: int) -> tuple[Path, int]:
    ts = get_typestore(Stores.ROS2_HUMBLE)
    JointState, Header, Time = (ts.types[n] for n in ("sensor_msgs/msg/JointState", "std_msgs/msg/Header",
                                                      "builtin_interfaces/msg/Time"))
    Array, Layout = ts.types["std_msgs/msg/Float64MultiArray"], ts.types["std_msgs/msg/MultiArrayLayout"]
    rng = np.random.default_rng(0)
    names = [f"arm_joint_{k}" for k in range(JOINTS)]
    count = 0
    with Writer(folder, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cj = w.add_connection("/joint_states", JointState.__msgtype__, typestore=ts)
        cc = w.add_connection("/arm_controller/commands", Array.__msgtype__, typestore=ts)
        t0 = 1_700_000_000_000_000_000
        for i in range(seconds * 100):
            t = t0 + i * 10_000_000 + int(rng.integers(0, 200_000))  # 0.2 ms jitter
            q = rng.normal(size=(3, JOINTS))
            w.write(cj, t + 150_000, ts.serialize_cdr(JointState(Header(Time(t // 10**9, t % 10**9), "base_link"),
                                                                 names, q[0], q[1], q[2]), JointState.__msgtype__))
            count += 1
            if i % 2 == 0:
                w.write(cc, t + 400_000, ts.serialize_cdr(Array(Layout([], 0), rng.normal(size=JOINTS)),
                                                          Array.__msgtype__))
                count += 1
    return next(folder.glob("*.mcap")), count


def with_decode(path: Path) -> dict[str, np.ndarray]:
    got = decode(path, {"/joint_states": [""], "/arm_controller/commands": ["data"]})
    js, cmd = got["/joint_states"], got["/arm_controller/commands"]
    out = {"stamp": js.header_stamp_ns, "cmd": np.column_stack(list(cmd.columns.values()))}
    for field in ("position", "velocity", "effort"):
        out[field] = np.column_stack([js.columns[f"{field}[{k}]"] for k in range(JOINTS)])
    return out


def with_rosbags(folder: Path) -> dict[str, np.ndarray]:
    cols: dict[str, list] = {"stamp": [], "position": [], "velocity": [], "effort": [], "cmd": []}
    with AnyReader([folder]) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/joint_states":
                cols["stamp"].append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
                cols["position"].append(msg.position)
                cols["velocity"].append(msg.velocity)
                cols["effort"].append(msg.effort)
            else:
                cols["cmd"].append(msg.data)
    return {k: np.array(v, dtype=np.int64) if k == "stamp" else np.stack(v) for k, v in cols.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=int, default=1000, help="seconds of bag (150 messages each)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    results.add_flag(ap)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "bag"
        t = time.perf_counter()
        path, count = write_bag(folder, args.seconds)
        written = time.perf_counter() - t
        ours, theirs = with_decode(path), with_rosbags(folder)
        for key in ours:
            if not np.array_equal(ours[key], theirs[key]):
                raise SystemExit(f"bench_ros2: decode and rosbags disagree on {key}")
        times: dict[str, list[float]] = {"decode": [], "rosbags": []}
        for _ in range(args.repeats):
            for name, fn, arg in (("decode", with_decode, path), ("rosbags", with_rosbags, folder)):
                t = time.perf_counter()
                fn(arg)
                times[name].append(time.perf_counter() - t)
        size = path.stat().st_size
    med = {k: statistics.median(v) for k, v in times.items()}
    result = {"cpu": cpu_model(), "messages": count, "bag_bytes": size, "write_s": written,
              "seconds": med, "messages_per_s": {k: count / v for k, v in med.items()},
              "speedup": med["rosbags"] / med["decode"], "repeats": args.repeats}
    if args.json:
        print(json.dumps(result, indent=1))
        return
    print(f"CPU: {result['cpu']}")
    print(f"bag: {count} messages ({args.seconds * 100} JointState with {JOINTS} joints at 100 Hz, "
          f"{count - args.seconds * 100} Float64MultiArray at 50 Hz), {size / 1e6:.1f} MB, written by rosbags in "
          f"{written:.1f} s")
    for name, label in (("decode", "plants.recording.foreign.decode"), ("rosbags", "rosbags AnyReader + deserialize")):
        print(f"  {label:<34} {med[name]:7.3f} s  {count / med[name]:>10,.0f} messages/s  (median of "
              f"{args.repeats})")
    print(f"  decode is {result['speedup']:.1f}x rosbags on this file; both give the same values")
    if args.results:
        body = (f"A ROS 2 bag of {count:,} messages ({args.seconds * 100:,} `sensor_msgs/msg/JointState` with {JOINTS} "
                f"joints at 100 Hz, {count - args.seconds * 100:,} `std_msgs/msg/Float64MultiArray` at 50 Hz; "
                f"{size / 1e6:.1f} MB, MCAP storage, written by rosbags), every field read, median of "
                f"{args.repeats}; both readers give the same values:\n\n"
                + results.table(["reader", "seconds", "messages/s"],
                                [[label, f"{med[name]:.3f}", f"{count / med[name]:,.0f}"] for name, label in
                                 (("decode", "`plants.recording.foreign.decode`"),
                                  ("rosbags", "rosbags `AnyReader` + `deserialize_cdr`"))])
                + f"\n\n`decode` is {result['speedup']:.1f}× rosbags' reader on this file.")
        print(f"wrote {results.write_section('ros2-decode', body, args.results)}")


if __name__ == "__main__":
    main()
