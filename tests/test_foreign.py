"""Foreign MCAP files by field path: ROS 2 bags written by rosbags (ros2msg and ros2idl schemas, CDR), protobuf
and JSON logs written with the plain mcap writer; list_topics, decode and info against what was written."""

import json

import numpy as np
import pytest
from google.protobuf import descriptor_pb2
from mcap.writer import Writer as McapWriter
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from plants.recording import FieldPathError, RecordingError, decode, list_topics
from plants.recording.foreign import cdr, mcapscan
from plants.recording.foreign import survey
from plants.recording.schema import message_class_from_schema

from conftest import worldmodel

TS = get_typestore(Stores.ROS2_HUMBLE)
T0 = 1_700_000_000_000_000_000
N = 200  # joint states at 100 Hz; commands at 50 Hz; imu at 100 Hz, twist at 20 Hz


def _types(*names):
    return [TS.types[n] for n in names]


JointState, Header, Time, F64Array, Layout, Imu, Vec3, Quat, Twist = _types(
    "sensor_msgs/msg/JointState", "std_msgs/msg/Header", "builtin_interfaces/msg/Time",
    "std_msgs/msg/Float64MultiArray", "std_msgs/msg/MultiArrayLayout", "sensor_msgs/msg/Imu",
    "geometry_msgs/msg/Vector3", "geometry_msgs/msg/Quaternion", "geometry_msgs/msg/Twist")


def _stamp(t):
    return Header(Time(t // 10**9, t % 10**9), "base")


def joint(i, joints=7, name="j", frame="base", little=True):
    t = T0 + i * 10_000_000
    s = t - 3000  # the header stamp: 3 us before the log time
    msg = JointState(Header(Time(s // 10**9, s % 10**9), frame),
                     [f"{name}{k}" for k in range(joints)], np.arange(joints) * 0.1 + i,
                     np.full(joints, -0.5 * i), np.array([], dtype=float))
    return t, bytes(TS.serialize_cdr(msg, JointState.__msgtype__, little_endian=little))


def write_ros2(folder, joint_messages=None):
    """A rosbags bag: /joint_states, /arm/commands (Float64MultiArray), /imu (Imu), /cmd_vel (Twist)."""
    with Writer(folder, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cj = w.add_connection("/joint_states", JointState.__msgtype__, typestore=TS)
        cc = w.add_connection("/arm/commands", F64Array.__msgtype__, typestore=TS)
        ci = w.add_connection("/imu", Imu.__msgtype__, typestore=TS)
        ct = w.add_connection("/cmd_vel", Twist.__msgtype__, typestore=TS)
        for i in range(N):
            t, data = joint_messages(i) if joint_messages else joint(i)
            w.write(cj, t, data)
            if i % 2 == 0:
                w.write(cc, t + 1000, TS.serialize_cdr(F64Array(Layout([], 0), np.array([i, -i, 0.25 * i])),
                                                       F64Array.__msgtype__))
            w.write(ci, t + 2000, TS.serialize_cdr(
                Imu(_stamp(t), Quat(0.0, 0.0, 0.0, 1.0), np.zeros(9), Vec3(i * 0.01, 2.0, -i * 0.5), np.eye(3).ravel(),
                    Vec3(0.0, 0.0, 9.81), np.zeros(9)), Imu.__msgtype__))
            if i % 5 == 0:
                w.write(ct, t + 3000, TS.serialize_cdr(Twist(Vec3(0.1 * i, 0.0, 0.0), Vec3(0.0, 0.0, -0.2 * i)),
                                                       Twist.__msgtype__))
    return next(folder.glob("*.mcap"))


@pytest.fixture(scope="module")
def ros2_bag(tmp_path_factory):
    return write_ros2(tmp_path_factory.mktemp("ros2") / "bag")


def test_list_topics_of_a_ros2_bag(ros2_bag):
    topics = {t.topic: t for t in list_topics(ros2_bag)}
    js, cmd, imu, tw = topics["/joint_states"], topics["/arm/commands"], topics["/imu"], topics["/cmd_vel"]
    assert (js.schema_name, js.schema_encoding, js.message_encoding) == ("sensor_msgs/msg/JointState", "ros2msg",
                                                                         "cdr")
    assert (js.messages, cmd.messages, imu.messages, tw.messages) == (N, N // 2, N, N // 5)
    assert js.rate_hz == pytest.approx(100.0) and cmd.rate_hz == pytest.approx(50.0)
    assert tw.rate_hz == pytest.approx(20.0)
    assert js.has_header_stamp and imu.has_header_stamp and not cmd.has_header_stamp and not tw.has_header_stamp
    assert [(f.path, f.size, f.type) for f in js.fields] == [("position", 7, "float64"), ("velocity", 7, "float64"),
                                                             ("effort", 0, "float64")]
    assert [(f.path, f.size) for f in cmd.fields] == [("layout.data_offset", 1), ("data", 3)]
    assert [f.path for f in tw.fields] == ["linear.x", "linear.y", "linear.z", "angular.x", "angular.y", "angular.z"]
    assert [(f.path, f.size) for f in imu.fields][4:6] == [("orientation_covariance", 9), ("angular_velocity.x", 1)]
    with mcapscan.opened(ros2_bag) as (f, size, _):  # from the summary and message indexes, not the whole file
        scan = mcapscan.indexed(f, size)
    assert scan is not None and sorted(len(t) for t in scan.times.values()) == [N // 5, N // 2, N, N]


def test_decode_a_ros2_bag_exactly(ros2_bag):
    got = decode(ros2_bag, {"/joint_states": ["position", "velocity"], "/arm/commands": ["data"],
                            "/imu": ["angular_velocity"], "/cmd_vel": [""]})
    js = got["/joint_states"]
    i = np.arange(N)
    t = T0 + i * 10_000_000
    assert np.array_equal(js.log_time_ns, t) and np.array_equal(js.header_stamp_ns, t - 3000)
    assert list(js.columns) == [f"position[{k}]" for k in range(7)] + [f"velocity[{k}]" for k in range(7)]
    assert np.array_equal(js.columns["position[3]"], np.arange(7)[3] * 0.1 + i)
    assert np.array_equal(js.columns["velocity[6]"], -0.5 * i)
    cmd = got["/arm/commands"]
    assert cmd.header_stamp_ns is None and np.array_equal(cmd.t_ns, t[::2] + 1000)
    assert np.array_equal(cmd.columns["data[2]"], 0.25 * i[::2])
    imu = got["/imu"]
    assert list(imu.columns) == ["angular_velocity.x", "angular_velocity.y", "angular_velocity.z"]
    assert np.array_equal(imu.columns["angular_velocity.z"], -i * 0.5) and np.array_equal(imu.header_stamp_ns, t)
    assert np.array_equal(got["/cmd_vel"].columns["angular.z"], -0.2 * i[::5])
    assert all(v.dtype == np.float64 for d in got.values() for v in d.columns.values())


def test_batches_match_rosbags_deserializer(tmp_path, monkeypatch):
    """Layouts that change (frame ids and joint names of other lengths, big-endian messages) are read in
    batches, one per layout, and agree exactly with rosbags' own deserializer, message by message."""
    def varied(i):
        return joint(i, frame="base" if i < 50 else "world_frame", name="j" if i % 3 else "joint_",
                     little=i % 4 != 1)

    bag = write_ros2(tmp_path / "bag", varied)
    sel = {"/joint_states": [""], "/imu": [""]}
    batched = decode(bag, sel)
    calls = []
    original = cdr.RosSchema._deserialize
    monkeypatch.setattr(cdr.RosSchema, "_deserialize", lambda self, got, bad, want, datas, rows, n, t_s: (
        calls.append(len(rows)), original(self, got, bad, want, datas, rows, n, t_s)))
    assert decode(bag, sel)["/joint_states"].columns.keys() == batched["/joint_states"].columns.keys()
    assert calls == []  # every message went through the batches
    monkeypatch.setattr(cdr, "MAX_LAYOUTS", 0)  # every message through rosbags
    one_by_one = decode(bag, sel)
    assert calls == [N, N]
    for topic in sel:
        a, b = batched[topic], one_by_one[topic]
        assert np.array_equal(a.header_stamp_ns, b.header_stamp_ns) and a.columns.keys() == b.columns.keys()
        for name in a.columns:
            assert np.array_equal(a.columns[name], b.columns[name]), (topic, name)
    assert np.array_equal(batched["/joint_states"].columns["position[0]"], np.arange(N, dtype=float))


IDL = "=" * 80 + "\n" + """IDL: geometry_msgs/msg/Twist
module geometry_msgs { module msg {
  struct Twist { geometry_msgs::msg::Vector3 linear; geometry_msgs::msg::Vector3 angular; };
}; };
""" + "=" * 80 + "\n" + """IDL: geometry_msgs/msg/Vector3
module geometry_msgs { module msg { struct Vector3 { double x; double y; double z; }; }; };
"""


def test_ros2idl_schema(tmp_path):
    """rosbags writes an 'ros2idl' schema where the message definition it is given is IDL."""
    with Writer(tmp_path / "bag", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/twist", Twist.__msgtype__, msgdef=IDL, rihs01=TS.hash_rihs01(Twist.__msgtype__))
        for i in range(50):
            w.write(c, T0 + i * 40_000_000, TS.serialize_cdr(Twist(Vec3(i, 2.0, 3.0), Vec3(0, 0, -i / 8)),
                                                             Twist.__msgtype__))
    bag = next((tmp_path / "bag").glob("*.mcap"))
    (info,) = list_topics(bag)
    assert (info.schema_encoding, info.rate_hz, info.messages) == ("ros2idl", pytest.approx(25.0), 50)
    assert [f.path for f in info.fields] == ["linear.x", "linear.y", "linear.z", "angular.x", "angular.y", "angular.z"]
    got = decode(bag, {"/twist": ["linear.x", "angular"]})["/twist"]
    assert list(got.columns) == ["linear.x", "angular.x", "angular.y", "angular.z"]
    assert np.array_equal(got.columns["linear.x"], np.arange(50.0))
    assert np.array_equal(got.columns["angular.z"], -np.arange(50) / 8)


def _proto_schema():
    fdp = descriptor_pb2.FileDescriptorProto(name="lab.proto", package="lab", syntax="proto3")
    inner = fdp.message_type.add(name="Inner")
    inner.field.add(name="z", number=1, type=descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE)
    F = descriptor_pb2.FieldDescriptorProto
    mixed = fdp.message_type.add(name="Arm")
    one, many = F.LABEL_OPTIONAL, F.LABEL_REPEATED
    for name, number, type_, label in (("x", 1, F.TYPE_DOUBLE, one), ("y", 2, F.TYPE_FLOAT, one),
                                       ("q", 3, F.TYPE_DOUBLE, many), ("mode", 4, F.TYPE_INT32, one),
                                       ("label", 6, F.TYPE_STRING, one)):
        mixed.field.add(name=name, number=number, type=type_, label=label)
    mixed.field.add(name="inner", number=5, type=F.TYPE_MESSAGE, type_name=".lab.Inner")
    flat = fdp.message_type.add(name="Flat")
    flat.field.add(name="a", number=1, type=F.TYPE_DOUBLE)
    flat.field.add(name="v", number=2, type=F.TYPE_DOUBLE, label=F.LABEL_REPEATED)
    return descriptor_pb2.FileDescriptorSet(file=[fdp]).SerializeToString()


def write_proto(path, q_length=lambda i: 3):
    data = _proto_schema()
    Arm, Flat = message_class_from_schema("lab.Arm", data), message_class_from_schema("lab.Flat", data)
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start("", "lab-logger")
        arm = w.register_channel("/arm", "protobuf", w.register_schema("lab.Arm", "protobuf", data))
        flat = w.register_channel("/flat", "protobuf", w.register_schema("lab.Flat", "protobuf", data))
        for i in range(100):
            t = T0 + i * 20_000_000
            msg = Arm(x=i * 1.5, y=i / 4, q=[i + k for k in range(q_length(i))], mode=i % 3, label="a",
                      inner={"z": -i})
            w.add_message(arm, log_time=t, publish_time=t, data=msg.SerializeToString())
            w.add_message(flat, log_time=t + 5, publish_time=t, data=Flat(a=i, v=[i, 2 * i]).SerializeToString())
        w.finish()
    return path


def test_protobuf_log(tmp_path, monkeypatch):
    path = write_proto(tmp_path / "lab.mcap")
    topics = {t.topic: t for t in list_topics(path)}
    assert [(f.path, f.size, f.type) for f in topics["/arm"].fields] == [
        ("x", 1, "double"), ("y", 1, "float"), ("q", 3, "double"), ("mode", 1, "int32"), ("inner.z", 1, "double")]
    assert topics["/arm"].rate_hz == pytest.approx(50.0) and not topics["/arm"].has_header_stamp
    got = decode(path, {"/arm": ["x", "y", "q", "mode", "inner"], "/flat": [""]})
    i = np.arange(100)
    arm = got["/arm"]
    assert list(arm.columns) == ["x", "y", "q[0]", "q[1]", "q[2]", "mode", "inner.z"]
    for name, want in (("x", i * 1.5), ("y", i / 4), ("q[2]", i + 2), ("mode", i % 3), ("inner.z", -i)):
        assert np.array_equal(arm.columns[name], want), name
    assert np.array_equal(got["/flat"].columns["v[1]"], 2 * i) and np.array_equal(got["/flat"].columns["a"], i)
    from plants.recording import codec

    original, used = codec.decode, []
    monkeypatch.setattr(codec, "decode", lambda *a, **k: used.append(1) or original(*a, **k))
    assert np.array_equal(decode(path, {"/flat": ["v"]})["/flat"].columns["v[0]"], i)
    assert used == [1]  # the flat message goes through the codec's batch decoder


JSON_SCHEMA = {"type": "object", "$defs": {"xy": {"type": "object", "properties": {"x": {"type": "number"},
                                                                                     "y": {"type": "integer"}}}},
               "properties": {"pos": {"$ref": "#/$defs/xy"}, "temp": {"type": ["number", "null"]},
                              "arr": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4},
                              "name": {"type": "string"}}}


def write_json(path, message=lambda i: {"pos": {"x": i / 2, "y": i}, "temp": 20 + i, "arr": [i, 0, 1, -i],
                                        "name": "s"}):
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start("", "json-logger")
        c = w.register_channel("/sensor", "json", w.register_schema("Sensor", "jsonschema",
                                                                    json.dumps(JSON_SCHEMA).encode()))
        for i in range(120):
            w.add_message(c, log_time=T0 + i * 100_000_000, publish_time=0, data=json.dumps(message(i)).encode())
        w.finish()
    return path


def test_json_log(tmp_path):
    path = write_json(tmp_path / "j.mcap")
    (info,) = list_topics(path)
    assert (info.schema_encoding, info.message_encoding, info.rate_hz) == ("jsonschema", "json", pytest.approx(10.0))
    assert [(f.path, f.size, f.type) for f in info.fields] == [("pos.x", 1, "number"), ("pos.y", 1, "integer"),
                                                               ("temp", 1, "number"), ("arr", 4, "number")]
    got = decode(path, {"/sensor": [""]})["/sensor"]
    i = np.arange(120)
    assert list(got.columns) == ["pos.x", "pos.y", "temp", "arr[0]", "arr[1]", "arr[2]", "arr[3]"]
    assert np.array_equal(got.columns["pos.x"], i / 2) and np.array_equal(got.columns["arr[3]"], -i)
    assert np.array_equal(got.log_time_ns, T0 + i * 100_000_000)


def test_error_lines(ros2_bag, tmp_path):
    with pytest.raises(FieldPathError, match=r"topic /joint_states has no field 'positon' .*numeric fields: "
                                             r"position\[7\], velocity\[7\], effort\[0\]"):
        decode(ros2_bag, {"/joint_states": ["positon"]})
    with pytest.raises(FieldPathError, match=r"/joint_states.name is not numeric \(string\[\]\)"):
        decode(ros2_bag, {"/joint_states": ["name"]})
    with pytest.raises(ValueError, match=r"no field 'angular_velocity.w' \(angular_velocity has x, y, z\)"):
        decode(ros2_bag, {"/imu": ["angular_velocity.w"]})
    with pytest.raises(RecordingError, match=r"no topic /joints; it has /arm/commands, /cmd_vel, /imu"):
        decode(ros2_bag, {"/joints": ["position"]})
    grows = write_ros2(tmp_path / "grows", lambda i: joint(i, joints=7 if i < 130 else 6))
    with pytest.raises(FieldPathError, match=r"field /joint_states.position: an array whose length changes within "
                                             r"the file \(7 values in the first message, 6 in the message at "
                                             r"t = 1.3 s\)"):
        decode(grows, {"/joint_states": ["position"]})
    proto = write_proto(tmp_path / "p.mcap", q_length=lambda i: 3 if i < 10 else 2)
    with pytest.raises(FieldPathError, match=r"/arm.q: an array whose length changes .*3 values in the first "
                                             r"message, 2 in the message at t = 0.2 s"):
        decode(proto, {"/arm": ["q"]})
    js = write_json(tmp_path / "j.mcap", lambda i: {"pos": {"x": 1}, "temp": None if i == 7 else 1, "arr": []})
    with pytest.raises(FieldPathError, match=r"/sensor.temp: the message at t = 0.7 s has no such field"):
        decode(js, {"/sensor": ["temp"]})


def test_truncated_bag_is_read_up_to_its_last_complete_chunk(ros2_bag, tmp_path):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(ros2_bag.read_bytes()[:-200])
    s = survey(cut)
    assert s.truncated and {t.topic for t in s.topics} == {"/joint_states", "/arm/commands", "/imu", "/cmd_vel"}
    got = decode(cut, {"/joint_states": ["position"]})["/joint_states"]
    assert got.truncated and len(got) == N  # one chunk: the summary was cut, not the data


def test_info_on_foreign_files(ros2_bag, tmp_path):
    res = worldmodel("info", ros2_bag)
    assert res.returncode == 0, res.stderr
    for text in ("without a worldmodel metadata record", "profile ros2", "/joint_states", "sensor_msgs/msg/JointState",
                 "ros2msg/cdr", "100 Hz", "position[7] float64", "angular_velocity.x float64",
                 f"--obs /joint_states.position /imu.orientation.x /cmd_vel.linear.x --action "
                 f"/arm/commands.data"):
        assert text in res.stdout, text
    data = json.loads(worldmodel("info", ros2_bag, "--json").stdout)
    assert data["foreign"] and {t["topic"]: t["messages"] for t in data["topics"]}["/imu"] == N
    assert data["topics"][0]["fields"][0] == {"path": "position", "size": 7, "type": "float64"}
    write_proto(tmp_path / "p.mcap")
    write_json(tmp_path / "j.mcap")
    res = worldmodel("info", tmp_path)
    assert res.returncode == 0, res.stderr
    for text in ("lab.Arm", "protobuf/protobuf", "inner.z double", "q[3] double", "Sensor", "jsonschema/json",
                 "arr[4] number", "--obs /sensor.pos.x"):
        assert text in res.stdout, text
    data = json.loads(worldmodel("info", tmp_path, "--json").stdout)
    assert [len(f["topics"]) for f in data["foreign"]] == [1, 2] and data["runs"] == []
