"""Following recordings while they are written: real writers, real MCAP bytes, truncated copies."""

import threading
import time

import numpy as np
import pytest

from plants.reactor import campaign, recording, simulate, sensors
from plants.recording import ChannelSpec, FieldSpec, RecordingError, RecordingWriter, read
from plants.recording.own.follow import Follower


def _collect(updates) -> dict:
    """Concatenate the samples of several polls: topic -> (t_ns, {field: array})."""
    out: dict = {}
    for up in updates:
        for topic, (t, cols) in up.samples.items():
            if topic not in out:
                out[topic] = ([], {k: [] for k in cols})
            out[topic][0].append(t)
            for k, v in cols.items():
                out[topic][1][k].append(v)
    return {tp: (np.concatenate(t), {k: np.concatenate(v) for k, v in c.items()}) for tp, (t, c) in out.items()}


def _assert_same(collected: dict, rec) -> None:
    assert set(collected) == set(rec.channels)
    for topic, (t, cols) in collected.items():
        np.testing.assert_array_equal(t, rec.channel(topic).t_ns)
        for k, v in cols.items():
            np.testing.assert_array_equal(v, rec.channel(topic).data[k], err_msg=f"{topic} {k}")


@pytest.fixture(scope="module")
def reactor_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("follow")
    cfg = simulate.ReactorCampaign(steps=400, sensors=sensors.SensorConfig(n_wavelengths=64),
                                   faults=("cooling_failure:10@20",))
    campaign.run_campaign(cfg, out, runs=1, seed=4)
    return out / "run-00000.mcap"


def test_a_finished_file_reads_as_read_does(reactor_file):
    with Follower(reactor_file) as f:
        up = f.poll()
        assert up.finished and f.incomplete_bytes == 0 and f.poll().empty
    rec = read(reactor_file)
    _assert_same(_collect([up]), rec)
    assert up.metadata["plant"] == "cstr" and up.metadata["faults"][0]["kind"] == "cooling_failure"
    assert [(e["name"], e["t_s"]) for e in up.events] == [(e["name"], e["t_s"]) for e in rec.events]


def test_a_truncated_copy_gives_its_whole_chunks_then_the_rest_when_it_grows(reactor_file, tmp_path):
    data = reactor_file.read_bytes()
    part = tmp_path / "part.mcap"
    part.write_bytes(data[:len(data) // 2])
    f = Follower(part)
    first = f.poll()
    assert not first.finished and f.incomplete_bytes > 0
    n_first = {t: len(v[0]) for t, v in first.samples.items()}
    assert 0 < sum(n_first.values()) < sum(len(c) for c in read(reactor_file).channels.values())
    assert f.poll().empty  # nothing new arrived
    with open(part, "ab") as out:  # the writer goes on: the rest of the bytes arrive
        out.write(data[len(data) // 2:])
    rest = f.poll()
    f.close()
    assert rest.finished and f.incomplete_bytes == 0
    _assert_same(_collect([first, rest]), read(reactor_file))


def _writer_channels():
    return (ChannelSpec("/x/sensors", "x.Sensors", "observation", (FieldSpec("T_K", "K"), FieldSpec("P_kPa", "kPa"))),
            ChannelSpec("/x/spectrum", "x.Spectrum", "observation", (FieldSpec("a", "AU", (64,), "float32"),)),
            ChannelSpec("/x/action", "x.Action", "action", (FieldSpec("u", "K"),)))


def test_the_follower_keeps_up_with_a_writer_in_another_thread(tmp_path):
    path = tmp_path / "live.mcap"
    sens, spec, act = _writer_channels()
    rng = np.random.default_rng(0)
    T = 1200
    values = {"T_K": rng.normal(330, 1, T), "P_kPa": rng.normal(120, 1, T), "a": rng.random((T, 64)).astype("f4"),
              "u": rng.uniform(280, 300, T)}
    started, done = threading.Event(), threading.Event()

    def write():
        with RecordingWriter(path, {"plant": "test"}) as w:
            started.set()
            for k in range(T):  # one message per channel and step, interleaved, as a live recorder writes
                t = np.array([k * 6_000_000_000])
                w.write_columns(sens, t, {"T_K": values["T_K"][k:k + 1], "P_kPa": values["P_kPa"][k:k + 1]})
                w.write_columns(spec, t, {"a": values["a"][k:k + 1]})
                w.write_columns(act, t, {"u": values["u"][k:k + 1]})
                if k % 100 == 99:
                    time.sleep(0.05)
        done.set()

    thread = threading.Thread(target=write)
    thread.start()
    started.wait(10)
    f = Follower(path)  # the final name does not exist yet: the writer's temporary file is followed
    updates, during = [], 0
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        up = f.poll()
        updates.append(up)
        if up.samples and not done.is_set():
            during += 1
        if up.finished:
            break
        time.sleep(0.01)
    thread.join()
    f.close()
    assert updates[-1].finished and during >= 2, "samples must arrive while the file is being written"
    assert f.file.name.startswith("live.mcap.tmp-")
    got = _collect(updates)
    np.testing.assert_array_equal(got["/x/sensors"][1]["T_K"], values["T_K"])
    np.testing.assert_array_equal(got["/x/spectrum"][1]["a"], values["a"])
    _assert_same(got, read(path))


def test_not_mcap_and_damage(tmp_path, reactor_file):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        Follower(bad).poll()
    data = bytearray(reactor_file.read_bytes())
    # a record length of 2^40 right after the magic: damage, raised, or reported and the stream ends there
    data[9:17] = (1 << 40).to_bytes(8, "little")
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match="damaged record at byte 8"):
        Follower(damaged).poll()
    up = Follower(damaged, damaged="skip").poll()
    assert up.finished and len(up.problems) == 1 and "damaged record at byte 8" in up.problems[0]


def test_a_live_recording_arrives_sample_by_sample(tmp_path):
    """write_run(pace_s=...) flushes every sample: a follower sees a few samples per poll, not a 64 KiB chunk's
    worth, and the finished file holds the same messages as one written all at once."""
    cfg = simulate.ReactorCampaign(steps=150, faults=("cooling_failure:10@6",),
                                   sensors=sensors.SensorConfig(n_wavelengths=64))
    run = simulate.simulate(cfg, 3, [0])[0]
    bulk, live = tmp_path / "bulk.mcap", tmp_path / "live.mcap"
    recording.write_run(cfg, run, bulk, 3, 1)
    writer = threading.Thread(target=recording.write_run, args=(cfg, run, live, 3, 1, 0.01))
    writer.start()
    f = Follower(live)
    updates, deadline = [], time.monotonic() + 60
    while time.monotonic() < deadline:
        up = f.poll()
        updates.append(up)
        if up.finished:
            break
        time.sleep(0.005)
    writer.join()
    f.close()
    per_poll = [len(up.samples["/cstr/sensors"][0]) for up in updates if "/cstr/sensors" in up.samples]
    assert sum(per_poll) == 150 and len(per_poll) >= 30 and max(per_poll) <= 20, per_poll
    _assert_same(_collect(updates), read(bulk))
    assert [e["name"] for e in read(live).events] == [e["name"] for e in run.events] and run.events
