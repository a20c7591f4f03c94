"""Damaged recordings: one byte flipped inside a chunk, a damaged record length, a damaged summary, on real reactor
recordings. Reading refuses them in one line naming the span, or (``damaged="skip"``, ``info``, ``monitor
--follow``) leaves the span out, reports it and reads the rest; the decode cache never holds one; a normalisation
statistic that is not finite never reaches a checkpoint."""

import json
import os
from collections import defaultdict
from io import BytesIO

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Footer
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import Writer

from conftest import worldmodel
from plants.reactor import campaign, sensors, simulate
from plants.recording import (FORMAT_VERSION, ChannelSpec, FieldSpec, RecordingError, RecordingWriter, cache_dir,
                              codec, read, read_many)
from plants.recording.own.follow import Follower
from worldmodel.config import DataConfig
from worldmodel.errors import DataError
from worldmodel.data import loader as D

DAMAGED = 1
"""The chunk the tests damage: one with chunks before and after it."""
TINY = ("--steps", 2, "--batch", 2, "--seq", 16, "--deter", 16, "--hidden", 16, "--stoch", 4, "--classes", 4,
        "--validate-every", 2, "--context", 4, "--quiet")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Three reactor runs, simulated and recorded once for the module."""
    out = tmp_path_factory.mktemp("runs")
    cfg = simulate.ReactorCampaign(steps=300, sensors=sensors.SensorConfig(n_wavelengths=64))
    campaign.run_campaign(cfg, out, runs=3, seed=2)
    return out


def _chunk_indexes(path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary().chunk_indexes


def _flip_in_chunk(src, dst, i=DAMAGED, where=0.5):
    """Copy src to dst with one byte flipped in the middle of chunk i's compressed data: the chunk's place from the
    summary's chunk index, its data (the record's last field) from mcap's own chunk parser. Returns the index."""
    data = bytearray(src.read_bytes())
    index = _chunk_indexes(src)[i]
    start, end = index.chunk_start_offset, index.chunk_start_offset + index.chunk_length
    chunk = Chunk.read(ReadDataStream(BytesIO(bytes(data[start + 9:end]))))  # after the opcode and length
    data[end - len(chunk.data) + int(len(chunk.data) * where)] ^= 0x10
    dst.write_bytes(bytes(data))
    return index


def _messages_outside_chunk(path, skip: int) -> dict[str, list[int]]:
    """topic -> log times of the messages in every chunk but ``skip``, by mcap's own stream reader."""
    with open(path, "rb") as f:
        topics = {c.id: c.topic for c in make_reader(f).get_summary().channels.values()}
    out, k = defaultdict(list), 0
    with open(path, "rb") as f:
        for record in StreamReader(f, emit_chunks=True).records:
            if isinstance(record, Chunk):
                if k != skip:
                    for m in breakup_chunk(record):
                        if hasattr(m, "log_time"):
                            out[topics[m.channel_id]].append(m.log_time)
                k += 1
    return out


def _assert_rest_read(rec, full, src, skip=DAMAGED):
    """rec holds exactly the messages of full outside chunk ``skip``, with full's values."""
    expected = _messages_outside_chunk(src, skip)
    later = _messages_outside_chunk(src, -1)
    assert sum(map(len, expected.values())) < sum(map(len, later.values()))  # something was left out
    assert set(rec.channels) == set(full.channels)  # channels declared in the damaged chunk: from the summary
    for topic, ch in full.channels.items():
        keep = np.isin(ch.t_ns, expected.get(topic, []))
        np.testing.assert_array_equal(rec.channel(topic).t_ns, ch.t_ns[keep])
        for name, values in ch.data.items():
            np.testing.assert_array_equal(rec.channel(topic).data[name], values[keep], err_msg=f"{topic} {name}")


def _span(index) -> str:
    return f"messages at t = {index.message_start_time / 1e9:g} to {index.message_end_time / 1e9:g} s"


def test_read_refuses_a_flipped_byte_naming_the_chunk_and_its_time_range(runs, tmp_path):
    src, bad = runs / "run-00000.mcap", tmp_path / "bad.mcap"
    index = _flip_in_chunk(src, bad)
    with pytest.raises(RecordingError) as err:
        read(bad)
    msg = str(err.value)
    assert msg.startswith(str(bad)) and "\n" not in msg
    assert f"chunk {DAMAGED} of 3" in msg and _span(index) in msg and "CRC" in msg, msg
    with pytest.raises(RecordingError, match=f"chunk {DAMAGED} of 3"):
        read(bad, damaged="error")


def test_skip_leaves_the_damaged_chunk_out_and_reads_the_chunks_after_it(runs, tmp_path):
    src, bad = runs / "run-00000.mcap", tmp_path / "bad.mcap"
    index = _flip_in_chunk(src, bad)
    rec = read(bad, damaged="skip")
    assert len(rec.damaged) == 1 and f"chunk {DAMAGED} of 3" in rec.damaged[0] and _span(index) in rec.damaged[0]
    assert any("damaged" in w and "left out" in w for w in rec.warnings) and not rec.truncated
    _assert_rest_read(rec, read(src), src)


def test_a_damaged_record_length_skips_to_the_next_chunk_by_the_chunk_index(runs, tmp_path):
    src, bad = runs / "run-00001.mcap", tmp_path / "length.mcap"
    data = bytearray(src.read_bytes())
    start = _chunk_indexes(src)[DAMAGED].chunk_start_offset
    data[start + 1:start + 9] = (1 << 40).to_bytes(8, "little")  # the chunk record's length
    bad.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=f"chunk {DAMAGED} of 3 .*framing"):
        read(bad)
    rec = read(bad, damaged="skip")
    assert len(rec.damaged) == 1 and not rec.truncated
    _assert_rest_read(rec, read(src), src)


def test_a_damaged_summary_is_refused_or_reported(runs, tmp_path):
    src, bad = runs / "run-00002.mcap", tmp_path / "summary.mcap"
    with open(src, "rb") as f:
        footer = [r for r in StreamReader(f).records if isinstance(r, Footer)][0]
    data = bytearray(src.read_bytes())
    data[footer.summary_start + 20] ^= 0x01  # inside the summary's first record
    bad.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match="summary section.*CRC"):
        read(bad)
    rec, full = read(bad, damaged="skip"), read(src)
    assert len(rec.damaged) == 1 and "summary section" in rec.damaged[0]
    for topic, ch in full.channels.items():  # the data section is whole: every message is read
        np.testing.assert_array_equal(rec.channel(topic).t_ns, ch.t_ns)


def test_info_reports_the_damaged_span_and_describes_the_rest(runs, tmp_path):
    src, bad = runs / "run-00000.mcap", tmp_path / "bad.mcap"
    index = _flip_in_chunk(src, bad)
    res = worldmodel("info", bad)
    # a damaged file is a bad file (README: exit 1), as a truncated one is; the description is printed in full
    assert res.returncode == 1 and "Traceback" not in res.stderr
    assert "DAMAGED" in res.stdout and "/cstr/sensors" in res.stdout
    assert f"chunk {DAMAGED} of 3" in res.stdout and _span(index) in res.stdout
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and f"damaged chunk {DAMAGED} of 3" in lines[0]
    res = worldmodel("info", bad, "--json")
    described = json.loads(res.stdout)
    skipped = read(bad, damaged="skip")
    assert len(described["damaged"]) == 1 and f"chunk {DAMAGED}" in described["damaged"][0]
    assert {c["topic"]: c["messages"] for c in described["channels"]} == skipped.message_counts


def test_train_refuses_a_damaged_file_in_one_line_and_writes_no_checkpoint(runs, tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    for name in ("run-00001.mcap", "run-00002.mcap"):
        (data / name).write_bytes((runs / name).read_bytes())
    _flip_in_chunk(runs / "run-00000.mcap", data / "run-00000.mcap")
    out = tmp_path / "train"
    res = worldmodel("train", data, "--out", out, *TINY)
    assert res.returncode == 1, res.stdout
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "run-00000.mcap" in lines[0] and f"chunk {DAMAGED} of 3" in lines[0], res.stderr
    assert "Traceback" not in res.stderr and not (out / "checkpoint.pt").exists()


def test_the_decode_cache_never_holds_a_damaged_file(runs, tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    for name in ("run-00000.mcap", "run-00001.mcap"):
        (data / name).write_bytes((runs / name).read_bytes())
    assert len(read_many(data)) == 2
    entries = sorted(cache_dir().iterdir())
    assert len(entries) == 1
    target = data / "run-00000.mcap"
    st = target.stat()
    _flip_in_chunk(runs / "run-00000.mcap", target)  # a flip that decodes (to wrong values) without the CRC check
    os.utime(target, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a later write, whatever the clock's grain
    for _ in range(2):  # refused, and still refused: no entry made for it
        with pytest.raises(RecordingError, match=f"run-00000.mcap: damaged chunk {DAMAGED}"):
            read_many(data)
    assert sorted(cache_dir().iterdir()) == entries


def test_the_follower_raises_or_reports_a_damaged_chunk_and_goes_on(runs, tmp_path):
    src, bad = runs / "run-00000.mcap", tmp_path / "bad.mcap"
    _flip_in_chunk(src, bad)
    with pytest.raises(RecordingError, match=f"damaged chunk {DAMAGED}"):
        Follower(bad).poll()
    with Follower(bad, damaged="skip") as f:
        up = f.poll()
    assert up.finished and len(up.problems) == 1 and f"damaged chunk {DAMAGED}" in up.problems[0]
    expected = _messages_outside_chunk(src, DAMAGED)
    full = read(src)
    for topic, (t_ns, cols) in up.samples.items():
        np.testing.assert_array_equal(np.sort(t_ns), np.sort(expected[topic]))
        keep = np.isin(full.channel(topic).t_ns, expected[topic])
        np.testing.assert_array_equal(cols[next(iter(cols))], full.channel(topic).data[next(iter(cols))][keep])
    assert set(up.samples) == {t for t in expected if t in full.channels}


def test_monitor_refuses_a_damaged_file_and_follow_reports_it(runs, tmp_path):
    run = tmp_path / "model"
    assert worldmodel("train", runs, "--out", run, *TINY).returncode == 0
    bad = tmp_path / "bad.mcap"
    _flip_in_chunk(runs / "run-00000.mcap", bad)
    res = worldmodel("monitor", run, bad, "--out", tmp_path / "mon", "--calibration-data", runs, "--samples", 2,
                     "--false-alarm-rate", "0.01", "--quiet")
    assert res.returncode == 1 and "Traceback" not in res.stderr
    assert [line for line in res.stderr.splitlines() if "damaged" in line][0].count(f"chunk {DAMAGED}") == 1
    assert f"damaged chunk {DAMAGED}" in res.stderr.strip().splitlines()[-1]
    res = worldmodel("monitor", run, bad, "--follow", "--out", tmp_path / "follow", "--samples", 2,
                     "--poll-seconds", "0.05", "--idle-timeout", "5", "--quiet")
    assert res.returncode == 0, res.stderr
    followed = json.loads((tmp_path / "follow" / "alarms.json").read_text())["runs"][0]
    events = [e for e in followed["events"] if e["kind"] == "damaged"]
    assert len(events) == 1 and f"chunk {DAMAGED}" in events[0]["message"] and followed["finished"]
    assert followed["steps"] > 0


def test_our_writer_stores_a_data_section_crc_that_covers_the_metadata_record(runs, tmp_path):
    """The metadata record lies outside every chunk: only the data-section CRC covers it."""
    src = sorted(runs.glob("*.mcap"))[0]
    data = bytearray(src.read_bytes())
    i = data.find(b"format_version")
    assert 0 < i < _chunk_indexes(src)[0].chunk_start_offset  # before the first chunk
    data[i + 20] ^= 0x01
    bad = tmp_path / "run-00000.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match="damaged data section.*CRC mismatch"):
        read(bad)


def test_a_data_section_crc_is_checked_where_the_writer_stored_one(tmp_path):
    """The plain mcap writer with data CRCs on: they cover the records outside chunks, such as the metadata."""
    spec = ChannelSpec("/x/obs", "x.Obs", "observation", (FieldSpec("T_K", "K"),))
    good, bad = tmp_path / "good.mcap", tmp_path / "bad.mcap"
    with open(good, "wb") as f:
        w = Writer(f, enable_data_crcs=True)
        w.start()
        w.add_metadata("worldmodel", {"format_version": json.dumps(FORMAT_VERSION), "plant": json.dumps("xy")})
        cid = w.register_channel(spec.topic, "protobuf", w.register_schema(spec.message, "protobuf",
                                                                            spec.schema_data), spec.metadata())
        for i, row in enumerate(codec.encode(spec, {"T_K": np.arange(5.0)})):
            w.add_message(cid, i * 1000, row.tobytes(), i * 1000)
        w.finish()
    rec = read(good)
    assert rec.metadata["plant"] == "xy" and rec.channel("/x/obs").data["T_K"].tolist() == [0, 1, 2, 3, 4]
    data = good.read_bytes()
    assert data.count(b'"xy"') == 1
    bad.write_bytes(data.replace(b'"xy"', b'"yx"'))
    with pytest.raises(RecordingError, match="damaged data section .*CRC"):
        read(bad)


def _write_plant(path, values: np.ndarray) -> None:
    """A plant of two readings and one input, written with the recording writer: values (T, 2)."""
    obs = ChannelSpec("/x/obs", "x.Obs", "observation", (FieldSpec("T_K", "K"), FieldSpec("P_kPa", "kPa")))
    act = ChannelSpec("/x/u", "x.U", "action", (FieldSpec("u", "K"),))
    t = np.arange(len(values), dtype=np.int64) * 1_000_000_000
    with RecordingWriter(path, {"plant": "x", "sample_period_s": 1.0}) as w:
        w.write_columns(obs, t, {"T_K": values[:, 0], "P_kPa": values[:, 1]})
        w.write_columns(act, t, {"u": np.sin(np.arange(len(values)) / 7.0)})


def test_a_normalisation_statistic_that_is_not_finite_is_refused_in_one_line(tmp_path):
    rng = np.random.default_rng(0)
    for i in range(4):
        values = np.column_stack([rng.normal(330, 1, 40), rng.normal(120, 1, 40)])
        values[20, 1] = 8e36  # finite, as the flipped byte decoded; its square is beyond float32
        _write_plant(tmp_path / f"run-{i:05d}.mcap", values)
    with pytest.raises(DataError) as err:
        D.load([tmp_path], DataConfig(validation_fraction=0.25), seq=16, cache=False)
    msg = str(err.value)
    assert "obs_std of /x/obs.P_kPa is not finite" in msg and "8e+36" in msg and "\n" not in msg, msg
    res = worldmodel("train", tmp_path, "--out", tmp_path / "train", "--validation-fraction", "0.25", *TINY)
    assert res.returncode == 1 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "not finite" in res.stderr and not (tmp_path / "train" / "checkpoint.pt").exists()
