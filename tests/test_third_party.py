"""Recordings written by someone else, from docs/recording-format.md alone: the plain ``mcap`` writer, protobuf
messages from a schema of their own (numbered as they like, zeros left out), metadata as they wrote it."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.writer import Writer

from conftest import worldmodel
from plants.recording import RecordingError, read, read_many

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
F = descriptor_pb2.FieldDescriptorProto
TYPES = {"double": F.TYPE_DOUBLE, "float": F.TYPE_FLOAT, "string": F.TYPE_STRING}


def message_type(name: str, fields, syntax: str = "proto3"):
    """(FileDescriptorSet bytes, message class) for fields [(name, number, type, repeated)]."""
    package, _, short = name.rpartition(".")
    proto = descriptor_pb2.FileDescriptorProto(name=f"{name}.proto", package=package, syntax=syntax)
    msg = proto.message_type.add(name=short)
    for fname, number, ftype, repeated in fields:
        msg.field.add(name=fname, number=number, type=TYPES[ftype],
                      label=F.LABEL_REPEATED if repeated else F.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(proto)
    return (descriptor_pb2.FileDescriptorSet(file=[proto]).SerializeToString(),
            message_factory.GetMessageClass(pool.FindMessageTypeByName(name)))


def write(path, metadata: dict, channels) -> None:
    """One file with the plain mcap writer: channels [(topic, message name, schema bytes, channel metadata,
    [serialized messages])], message k at k seconds; metadata values written as given."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("worldmodel", metadata)
        for topic, name, schema, meta, datas in channels:
            cid = w.register_channel(topic, "protobuf", w.register_schema(name, "protobuf", schema), meta)
            for k, d in enumerate(datas):
                w.add_message(cid, k * 10**9, d, k * 10**9, k)
        w.finish()


def fields_meta(*names, **shapes) -> str:
    return json.dumps([{"name": n, **({"shape": list(shapes[n])} if n in shapes else {})} for n in names])


MINIMAL = {"format_version": json.dumps("2.1")}


def test_the_third_party_example_records_trains_and_evaluates(tmp_path):
    out = tmp_path / "tank"
    res = subprocess.run([sys.executable, str(EXAMPLES / "third_party_writer.py"), "--out", str(out), "--runs", "4",
                          "--samples", "100", "--train-steps", "4"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    source = (EXAMPLES / "third_party_writer.py").read_text()
    assert "import plants" not in source and "from plants" not in source and "from worldmodel" not in source
    assert "plant tank, format 2.1" in res.stdout and "4 recordings" in res.stdout
    rec = read(out / "recordings" / "run-00002.mcap")
    assert rec.channel("/tank/level").spec.numbers == (2, 3)  # the example's own numbering
    valve = rec.channel("/tank/valve").data["inflow_L_per_s"]
    assert len(valve) == 100 and (valve == 0).any() and (valve > 0).any()  # zeros left out by proto3, read as 0
    level = rec.channel("/tank/level").data["level_m"]
    assert np.abs(level - rec.channel("/tank/state").data["level_m"]).max() < 0.05  # readings, not garbage
    assert (out / "model" / "checkpoint.pt").is_file()
    report = json.loads((out / "report" / "metrics.json").read_text())
    assert report["data"]["plant"] == "tank"
    assert report["data"]["dimensions"] == ["/tank/level.level_m", "/tank/level.outflow_L_per_s"]
    assert all(math.isfinite(v) for v in report["models"]["model"]["nmse"]["mean"])


@pytest.mark.parametrize("syntax", ["proto3", "proto2"])
def test_the_schema_field_numbers_and_types_are_the_ones_decoded(tmp_path, syntax):
    """Numbers not from 1, not in list order, a float scalar, a float array: as the schema says, on the fast
    path (proto3 leaves zeros out) and through the protobuf parser (an unknown field in some messages; proto2's
    unpacked arrays)."""
    schema, cls = message_type("lab.Probe", [("temp_K", 7, "double", False), ("gain", 3, "float", False),
                                             ("spectrum", 12, "float", True), ("note", 20, "string", False)], syntax)
    msgs = []
    for k in range(6):
        m = cls(temp_K=0.0 if k == 2 else 300.0 + k, gain=0.0 if k % 2 else 0.5 * k, spectrum=[k, 0, -k])
        if k >= 4:
            m.note = "recalibrated"  # a schema field that the field list leaves out
        msgs.append(m.SerializeToString())
    write(tmp_path / "probe.mcap", MINIMAL, [("/probe", "lab.Probe", schema,
                                              {"role": "observation", "doc": "",
                                               "fields": fields_meta("temp_K", "gain", "spectrum", spectrum=(3,))},
                                              msgs)])
    ch = read(tmp_path / "probe.mcap").channel("/probe")
    np.testing.assert_array_equal(ch.data["temp_K"], [300, 301, 0, 303, 304, 305])
    np.testing.assert_array_equal(ch.data["gain"], [0, 0, 1, 0, 2, 0])
    np.testing.assert_array_equal(ch.data["spectrum"], [[k, 0, -k] for k in range(6)])
    assert ch.data["gain"].dtype == np.float32 and ch.data["temp_K"].dtype == np.float64
    assert ch.spec.numbers == (7, 3, 12)


@pytest.mark.parametrize("fields, schema_fields, message", [
    (fields_meta("a", "b"), [("a", 1, "double", False)], "field b of 'fields' is not in the schema's t.X"),
    (fields_meta("a"), [("a", 4, "double", True)], "field a: repeated in the schema; give its shape"),
    (fields_meta("a", a=(2,)), [("a", 1, "double", False)], "gives shape [2], but the schema's field is not"),
    (json.dumps([{"name": "a", "dtype": "float32"}]), [("a", 1, "double", False)], "'fields' says dtype float32"),
    ("a, b", [("a", 1, "double", False)], "'fields' is not JSON"),
])
def test_a_schema_that_does_not_match_the_field_list_is_one_line(tmp_path, fields, schema_fields, message):
    schema, _ = message_type("t.X", schema_fields)
    write(tmp_path / "x.mcap", MINIMAL, [("/x", "t.X", schema, {"role": "observation", "fields": fields}, [])])
    with pytest.raises(RecordingError, match="channel /x") as err:
        read(tmp_path / "x.mcap")
    assert message in str(err.value) and "\n" not in str(err.value)
    res = worldmodel("info", tmp_path / "x.mcap")
    assert res.returncode == 1 and "Traceback" not in res.stderr and message in res.stderr


def _tank_runs(folder: Path, runs: int, channel_meta, metadata=MINIMAL, samples: int = 60) -> None:
    """Tank runs with only the given metadata: level (observation) and inflow (action, often 0)."""
    folder.mkdir(parents=True, exist_ok=True)
    level_schema, level = message_type("tank.Level", [("level_m", 1, "double", False)])
    valve_schema, valve = message_type("tank.Valve", [("inflow", 1, "double", False)])
    for r in range(runs):
        rng = np.random.default_rng(r)
        u = (rng.random(samples) < 0.5).astype(float)
        h = 1.0 + np.cumsum(0.05 * (u - 0.5))
        write(folder / f"run-{r:05d}.mcap", metadata, [
            ("/tank/level", "tank.Level", level_schema, channel_meta("observation", "level gauge", "level_m"),
             [level(level_m=v).SerializeToString() for v in h]),
            ("/tank/valve", "tank.Valve", valve_schema, channel_meta("action", "inflow valve", "inflow"),
             [valve(inflow=v).SerializeToString() for v in u])])


def test_json_quoted_role_and_doc_are_read_as_text(tmp_path):
    quoted = lambda role, doc, name: {"role": json.dumps(role), "doc": json.dumps(doc), "fields": fields_meta(name)}
    _tank_runs(tmp_path / "tank", 3, quoted)
    rec = read(tmp_path / "tank" / "run-00000.mcap")
    assert rec.channel("/tank/level").role == "observation" and rec.channel("/tank/level").spec.doc == "level gauge"
    assert rec.channel("/tank/valve").role == "action"
    from worldmodel.cli import main
    assert main(["train", str(tmp_path / "tank"), "--out", str(tmp_path / "m"), "--steps", "2", "--seq", "16",
                 "--batch", "2", "--warmup", "1", "--deter", "8", "--hidden", "8", "--stoch", "2", "--classes", "2",
                 "--context", "8", "--validate-every", "2", "--quiet"]) == 0


def test_an_unknown_role_is_one_line_naming_the_channel(tmp_path):
    _tank_runs(tmp_path, 1, lambda role, doc, name: {"role": "sensor" if role == "observation" else role,
                                                     "doc": doc, "fields": fields_meta(name)})
    with pytest.raises(RecordingError, match=r"channel /tank/level: role 'sensor'; the role is one of observation"):
        read(tmp_path / "run-00000.mcap")


def test_info_without_optional_metadata(tmp_path):
    """Only format_version: no 'plant None', no crash on a folder; steps and period from the channels."""
    _tank_runs(tmp_path / "tank", 2, lambda role, doc, name: {"role": role, "doc": doc, "fields": fields_meta(name)})
    res = worldmodel("info", tmp_path / "tank" / "run-00000.mcap")
    assert res.returncode == 0, res.stderr
    assert "plant unknown  format 2.1" in res.stdout and "60 steps every 1 s" in res.stdout
    assert "None" not in res.stdout
    res = worldmodel("info", tmp_path / "tank")
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr
    assert "plant unknown, format 2.1" in res.stdout and "run-00001.mcap  60 steps" in res.stdout
    assert "None" not in res.stdout and "policies" not in res.stdout
    data = json.loads(worldmodel("info", tmp_path / "tank" / "run-00000.mcap", "--json").stdout)
    assert data["plant"] is None and data["samples"] == 60 and data["sample_period_s"] == 1.0


def test_a_channel_not_decoded_is_named_when_asked_for(tmp_path):
    _tank_runs(tmp_path, 1, lambda role, doc, name: {"role": role, "doc": doc} if role == "observation"
               else {"role": role, "doc": doc, "fields": fields_meta(name)})
    rec = read_many(tmp_path)[0]
    with pytest.raises(RecordingError, match=r"no channel /tank/level \(it is not numeric, or carries no worldmodel "
                                             r"field list\); it has /tank/valve"):
        rec.channel("/tank/level")
