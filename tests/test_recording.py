"""The MCAP recording format: round trip, generic tools, and every kind of bad input."""

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from conftest import rerun_cli
from plants.reactor import campaign, simulate
from plants.recording import (FORMAT_VERSION, ChannelSpec, FieldSpec, RecordingError, RecordingWriter, codec, read,
                              read_many)


@pytest.fixture(scope="module")
def small_campaign(tmp_path_factory):
    """Four reactor runs with faults, simulated and recorded once for the module."""
    cfg = simulate.ReactorCampaign(steps=300, faults=("cooling_failure:15@3", "sensor_bias:2@5"))
    out = tmp_path_factory.mktemp("campaign")
    campaign.run_campaign(cfg, out, runs=4, seed=11)
    return cfg, out, simulate.simulate(cfg, 11, range(4))


def test_round_trip_equals_the_simulation(small_campaign):
    cfg, out, runs = small_campaign
    run = runs[2]
    rec = read(out / "run-00002.mcap")
    readings, spectrum = simulate.measure(cfg, run)
    state = rec.channel("/cstr/state")
    for k, v in run.state.items():
        np.testing.assert_array_equal(state.data[k], v)
    for k, v in readings.items():
        np.testing.assert_array_equal(rec.channel("/cstr/sensors").data[k], v)
    np.testing.assert_array_equal(rec.channel("/cstr/spectrum").data["absorbance"], spectrum)
    np.testing.assert_array_equal(rec.channel("/cstr/action").data["coolant_inlet_K"], run.action)
    np.testing.assert_array_equal(state.t_ns, np.arange(cfg.steps) * int(cfg.sample_period_min * 60e9))
    assert rec.channel("/cstr/sensors").units["P_kPa"] == "kPa"
    assert rec.channel("/cstr/spectrum").spec.extra_value("wavelengths_nm")[0] == pytest.approx(200.0)


def test_coolant_readings_show_the_interval_before_the_sample(small_campaign):
    """Format 2.0: the coolant an instrument reads at sample k flowed over k-1 -> k, not the input chosen at k."""
    _, out, _ = small_campaign
    rec = read(out / "run-00000.mcap")  # a cooling failure (+15 K at 180 s) steps the applied coolant
    applied = rec.channel("/cstr/state").data["coolant_inlet_K"]
    read_K = rec.channel("/cstr/sensors").data["coolant_inlet_K"]
    noise = read_K[1:] - applied[:-1]
    assert abs(noise.mean()) < 0.05 and 0.05 < noise.std() < 0.2  # sigma 0.1 K around the value held before
    assert abs(read_K[0] - applied[0]) < 0.5


def test_metadata_records_seed_config_faults_and_versions(small_campaign):
    cfg, out, runs = small_campaign
    meta = read(out / "run-00001.mcap").metadata
    assert meta["format_version"] == FORMAT_VERSION
    assert meta["plant"] == "cstr" and meta["seed"] == 11 and meta["run_index"] == 1
    assert meta["sample_period_s"] == pytest.approx(6.0) and meta["steps"] == 300
    assert meta["config"]["plant"]["UA_J_per_min_K"] == 5e4
    assert {f["kind"] for f in meta["faults"]} == {"cooling_failure", "sensor_bias"}
    assert meta["policy"] == runs[1].plan.policy
    assert "numpy" in meta["versions"] and "plants" in meta["versions"]
    assert meta["action_channels"] == ["/cstr/action"]


def test_fault_events_are_ground_truth(small_campaign):
    _, out, _ = small_campaign
    rec = read(out / "run-00000.mcap")
    faults = {e["name"]: e for e in rec.events if e["kind"] == "fault"}
    assert faults["cooling_failure"]["t_s"] == pytest.approx(180.0)
    assert faults["cooling_failure"]["magnitude"] == 15.0
    assert faults["sensor_bias"]["target"] == "T_K"
    # the recorded effects start at the onsets
    state, sensors = rec.channel("/cstr/state"), rec.channel("/cstr/sensors")
    t = state.t_s
    applied = state.data["coolant_inlet_K"] - rec.channel("/cstr/action").data["coolant_inlet_K"]
    assert np.allclose(applied[t < 180], 0) and np.allclose(applied[t >= 180], 15.0)
    err = sensors.data["T_K"] - state.data["T_K"]
    assert abs(err[t < 300].mean()) < 0.05 and err[t >= 300].mean() == pytest.approx(2.0, abs=0.05)


def test_rerun_mcap_check_passes(small_campaign):
    _, out, _ = small_campaign
    res = subprocess.run([rerun_cli(), "mcap", "check", str(out / "run-00000.mcap")], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "/cstr/sensors" in res.stdout


def test_rerun_mcap_convert_decodes_fields(small_campaign, tmp_path):
    _, out, _ = small_campaign
    rrd = tmp_path / "run.rrd"
    res = subprocess.run([rerun_cli(), "mcap", "convert", str(out / "run-00000.mcap"), "-o", str(rrd)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    printed = subprocess.run([rerun_cli(), "rrd", "print", "-vvv", str(rrd)], capture_output=True, text=True,
                             timeout=120).stdout
    # decoded protobuf fields, not opaque bytes
    assert 'Struct("T_K": non-null Float64' in printed
    assert '"absorbance": List(non-null Float32)' in printed or '"absorbance"' in printed
    assert "TextLog" in printed  # the foxglove.Log mirror of the events becomes a text log


def test_writer_is_atomic_on_error(tmp_path):
    spec = ChannelSpec("/x", "t.X", "observation", (FieldSpec("a"),))
    target = tmp_path / "run.mcap"
    with pytest.raises(RuntimeError):
        with RecordingWriter(target, {"plant": "test"}) as w:
            w.write_columns(spec, np.arange(3), {"a": np.ones(3)})
            raise RuntimeError("simulated crash")
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_while_the_file_is_finished_leaves_nothing(tmp_path, monkeypatch):
    """Ctrl-C can land after the last message, inside finish or fsync: the file must not get its final name."""
    spec = ChannelSpec("/x", "t.X", "observation", (FieldSpec("a"),))
    target = tmp_path / "run.mcap"

    def interrupted(fd):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "fsync", interrupted)
    with pytest.raises(KeyboardInterrupt):
        with RecordingWriter(target, {"plant": "test"}) as w:
            w.write_columns(spec, np.arange(3), {"a": np.ones(3)})
    assert list(tmp_path.iterdir()) == []


def test_existing_recordings_are_never_replaced_silently(small_campaign):
    cfg, out, _ = small_campaign
    before = (out / "run-00000.mcap").read_bytes()
    with pytest.raises(FileExistsError):
        campaign.run_campaign(cfg, out, runs=4, seed=99)
    assert (out / "run-00000.mcap").read_bytes() == before


def test_not_an_mcap_file(tmp_path):
    bad = tmp_path / "notes.mcap"
    bad.write_text("hello, not a recording\n")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        read(bad)


def test_truncated_file_recovers_complete_chunks(small_campaign, tmp_path):
    _, out, _ = small_campaign
    data = (out / "run-00003.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    rec = read(cut)
    assert rec.truncated and "truncated" in rec.warnings[0]
    full = read(out / "run-00003.mcap")
    n = len(rec.channel("/cstr/spectrum"))
    assert 0 < n < len(full.channel("/cstr/spectrum"))
    np.testing.assert_array_equal(rec.channel("/cstr/spectrum").data["absorbance"],
                                  full.channel("/cstr/spectrum").data["absorbance"][:n])


def test_missing_channel_names_what_exists(small_campaign):
    _, out, _ = small_campaign
    with pytest.raises(RecordingError, match="missing channel.*/cstr/nothing.*it has"):
        read(out / "run-00000.mcap", topics=["/cstr/nothing"])


def _write_raw(path, metadata, spec, datas):
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("worldmodel", metadata)
        sid = w.register_schema(spec.message, "protobuf", spec.schema_data)
        cid = w.register_channel(spec.topic, "protobuf", sid, spec.metadata())
        for i, d in enumerate(datas):
            w.add_message(cid, i * 1000, d, i * 1000)
        w.finish()


def test_unknown_format_version(tmp_path):
    spec = ChannelSpec("/x", "t.X", "observation", (FieldSpec("a"),))
    _write_raw(tmp_path / "v9.mcap", {"format_version": "9.0"}, spec, [spec.message_class(a=1.0).SerializeToString()])
    with pytest.raises(RecordingError, match="format version 9.0 is not supported"):
        read(tmp_path / "v9.mcap")


def test_a_channel_without_messages_reads_as_empty(tmp_path):
    spec = ChannelSpec("/x", "t.X", "observation", (FieldSpec("a", "K"), FieldSpec("v", shape=(3,))))
    with RecordingWriter(tmp_path / "empty.mcap", {"plant": "test"}) as w:
        w.channel(spec)
    ch = read(tmp_path / "empty.mcap").channel("/x")
    assert len(ch) == 0 and ch.data["a"].shape == (0,)


def test_nan_values_are_reported_with_their_time(tmp_path):
    spec = ChannelSpec("/x", "t.X", "observation", (FieldSpec("a", "K"),))
    with RecordingWriter(tmp_path / "nan.mcap", {"plant": "test"}) as w:
        w.write_columns(spec, np.arange(4) * 10**9, {"a": np.array([1.0, 2.0, np.nan, np.inf])})
    with pytest.raises(RecordingError, match=r"field a has non-finite .* 2 messages, first at t = 2.0 s"):
        read(tmp_path / "nan.mcap")
    assert np.isnan(read(tmp_path / "nan.mcap", check_finite=False).channel("/x").data["a"][2])


def test_messages_from_a_generic_protobuf_writer_decode(tmp_path):
    """Other tools omit zero fields and may order differently: the reader falls back to protobuf parsing."""
    spec = ChannelSpec("/x", "t.X", "observation", (FieldSpec("a"), FieldSpec("v", shape=(3,), dtype="float32")))
    msgs = [spec.message_class(a=0.0, v=[1, 2, 3]), spec.message_class(a=2.5, v=[0, 0, 0])]
    _write_raw(tmp_path / "generic.mcap", {"format_version": FORMAT_VERSION}, spec,
               [m.SerializeToString() for m in msgs])
    ch = read(tmp_path / "generic.mcap").channel("/x")
    np.testing.assert_array_equal(ch.data["a"], [0.0, 2.5])
    np.testing.assert_array_equal(ch.data["v"], [[1, 2, 3], [0, 0, 0]])


def test_codec_output_is_valid_protobuf():
    spec = ChannelSpec("/x", "t.X", "observation", (FieldSpec("a"), FieldSpec("v", shape=(2, 2), dtype="float32")))
    cols = {"a": np.array([0.0, -1.5]), "v": np.arange(8, dtype=np.float32).reshape(2, 2, 2)}
    raw = codec.encode(spec, cols)
    m = spec.message_class.FromString(raw[1].tobytes())
    assert m.a == -1.5 and list(m.v) == [4, 5, 6, 7]


def test_folder_read_uses_and_invalidates_the_cache(small_campaign, tmp_path):
    cfg, out, _ = small_campaign
    folder = tmp_path / "data"
    folder.mkdir()
    for name in ("run-00000.mcap", "run-00001.mcap"):
        (folder / name).write_bytes((out / name).read_bytes())
    first = read_many(folder)
    cache_root = Path(os.environ["WORLDMODEL_CACHE"])
    assert len(list(cache_root.iterdir())) == 1
    second = read_many(folder)
    np.testing.assert_array_equal(first[1].channel("/cstr/spectrum").data["absorbance"],
                                  second[1].channel("/cstr/spectrum").data["absorbance"])
    assert first[1].metadata == second[1].metadata and first[0].events == second[0].events
    # a changed file is a different data set
    (folder / "run-00001.mcap").write_bytes((out / "run-00002.mcap").read_bytes())
    third = read_many(folder)
    assert third[1].metadata["run_index"] == 2
    assert len(list(cache_root.iterdir())) == 2


def test_empty_folder_and_missing_path(tmp_path):
    with pytest.raises(RecordingError, match="holds no .mcap"):
        read_many(tmp_path)
    with pytest.raises(RecordingError, match="no such file"):
        read_many(tmp_path / "absent")


def test_the_cache_keeps_channels_that_omit_zero_fields(tmp_path):
    """proto3 writers leave out fields equal to 0.0: such channels are cached like any other (the spec's message
    class, built at run time, is never pickled), read back from the cache, and trained on."""
    obs = ChannelSpec("/x", "ext.Obs", "observation", (FieldSpec("a", "K"), FieldSpec("v", shape=(3,), dtype="float32")))
    act = ChannelSpec("/u", "ext.Valve", "action", (FieldSpec("q", "L/s"),))
    data = tmp_path / "data"
    data.mkdir()
    for r in range(3):
        u = (np.random.default_rng(r).random(40) < 0.5).astype(float)  # the valve shut (0.0) half of the time
        with open(data / f"run-{r:05d}.mcap", "wb") as f:
            w = Writer(f)
            w.start()
            w.add_metadata("worldmodel", {"format_version": f'"{FORMAT_VERSION}"'})
            for spec, msgs in ((obs, [obs.message_class(a=0.0 if k % 3 else k, v=[k, 0, 1]) for k in range(40)]),
                               (act, [act.message_class(q=q) for q in u])):
                cid = w.register_channel(spec.topic, "protobuf",
                                         w.register_schema(spec.message, "protobuf", spec.schema_data), spec.metadata())
                for k, m in enumerate(msgs):
                    w.add_message(cid, k * 10**9, m.SerializeToString(), k * 10**9)
            w.finish()
    first = read_many(data)
    cache_root = Path(os.environ["WORLDMODEL_CACHE"])
    assert [p.name for p in cache_root.iterdir() if ".tmp-" in p.name] == []
    assert len(list(cache_root.iterdir())) == 1
    second = read_many(data)
    assert isinstance(second[2].channel("/u").data["q"], np.memmap)  # from the cache
    np.testing.assert_array_equal(second[2].channel("/u").data["q"], first[2].channel("/u").data["q"])
    np.testing.assert_array_equal(second[1].channel("/x").data["a"], [k if k % 3 == 0 else 0 for k in range(40)])
    assert second[0].channel("/x").spec.message_class(a=1.0).a == 1.0  # rebuilt when first used
    from worldmodel.cli import main
    assert main(["train", str(data), "--out", str(tmp_path / "m"), "--obs", "/x", "--action", "/u", "--steps", "2",
                 "--seq", "16", "--batch", "2", "--warmup", "1", "--deter", "8", "--hidden", "8", "--stoch", "2",
                 "--classes", "2", "--context", "8", "--validate-every", "2", "--quiet"]) == 0
    assert len(list(cache_root.iterdir())) == 1  # train read the same cache entry


def test_a_cache_that_cannot_be_written_costs_speed_only(small_campaign, tmp_path, monkeypatch):
    """Anything going wrong while the cache is written (here: the disk fills up) leaves no temporary folder."""
    _, out, _ = small_campaign

    def full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "save", full)
    runs = read_many(out / "run-00000.mcap")
    assert runs[0].metadata["run_index"] == 0
    assert list(Path(os.environ["WORLDMODEL_CACHE"]).iterdir()) == []
