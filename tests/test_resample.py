"""Aligning topics at their own rates to one clock (plants.recording.foreign.resample), on constructed Decoded
values."""

import numpy as np
import pytest

from plants.recording import RecordingError
from plants.recording.foreign import Decoded
from plants.recording.foreign.resample import AGE, SEGMENT, Source, align, ages, recordings, split_segment

MS = 1_000_000


def topic(name, t_ms, header_ms=None, **cols):
    t = (np.asarray(t_ms, np.float64) * MS).astype(np.int64)
    h = None if header_ms is None else (np.asarray(header_ms, np.float64) * MS).astype(np.int64)
    return Decoded(name, t, h, {k: np.asarray(v, np.float64) for k, v in cols.items()})


def build(obs, action, rate_hz=None, **kw):
    al, tops = align(obs, action, rate_hz, name="f.mcap", **kw)
    src = Source(tuple(o.topic for o in obs), tuple(a.topic for a in action), rate_hz)
    return al, recordings("f.mcap", al, tops, src)


def test_sample_and_hold_values_and_ages_exact():
    # observations at 100 Hz (10 ms) and 40 Hz (25 ms); clock 50 Hz (20 ms) from the later first stamp (0 ms)
    fast = topic("/fast", np.arange(0, 200, 10), x=np.arange(20))
    slow = topic("/slow", np.arange(0, 200, 25), y=np.arange(8) * 10.0)
    cmd = topic("/cmd", np.arange(0, 200, 20), u=np.arange(10) * 100.0)
    al, [rec] = build([fast, slow], [cmd], rate_hz=50)
    ticks = np.arange(0, 176, 20)  # up to the earliest last stamp: /slow's 175 ms
    assert np.array_equal(rec.channel("/fast").t_ns, ticks * MS)
    assert np.array_equal(rec.channel("/fast").data["x"], ticks // 10)
    held = ticks // 25  # the last /slow message at or before each tick
    assert np.array_equal(rec.channel("/slow").data["y"], held * 10.0)
    assert np.allclose(ages(rec)["/slow"], (ticks - held * 25) / 1e3)
    assert np.allclose(ages(rec)["/fast"], 0)
    assert rec.sample_period_s == pytest.approx(0.02)
    assert rec.metadata["observation_channels"] == ["/fast", "/slow"]
    assert rec.metadata["action_channels"] == ["/cmd"]
    assert rec.metadata["source"]["rate_hz"] == pytest.approx(50)
    top = rec.metadata["alignment"]["topics"]["/slow"]
    # ticks 0, 20, 40, 60, 80, ...: /slow's messages 0, 0, 1, 2, 3, 4, 4, 5, 6: two ticks repeat the previous one
    assert top["held_share"] == pytest.approx(2 / 9)
    assert top["age_max_s"] == pytest.approx(0.020)
    assert rec.metadata["alignment"]["topics"]["/fast"]["used"] == 9
    assert AGE not in [f.name for f in rec.channel("/slow").spec.fields]
    assert rec.channel("/slow").matrix().shape == (9, 1)


def test_actions_held_from_their_stamps():
    obs = topic("/obs", np.arange(0, 101, 10), x=np.arange(11))
    # commands between ticks: the one at 15 ms is in force from the tick at 20 ms, the one at 20 ms from 20 ms
    cmd = topic("/cmd", [0, 15, 20, 55, 100], u=[1, 2, 3, 4, 5])
    _, [rec] = build([obs], [cmd], rate_hz=100)
    u = rec.channel("/cmd").data["u"]
    assert u.tolist() == [1, 1, 3, 3, 3, 3, 4, 4, 4, 4, 5]
    assert rec.channel("/cmd").role == "action"


def test_header_stamps_preferred_over_log_times():
    # logged 5 ms late and out of order; the header stamps say when each was sampled
    obs = topic("/obs", [15, 5, 25, 35, 45], header_ms=[10, 0, 20, 30, 40], x=[1, 0, 2, 3, 4])
    cmd = topic("/cmd", np.arange(0, 41, 10), u=np.arange(5))
    _, [rec] = build([obs], [cmd])
    assert rec.channel("/obs").data["x"].tolist() == [0, 1, 2, 3, 4]
    assert np.allclose(ages(rec)["/obs"], 0)
    assert rec.metadata["alignment"]["topics"]["/obs"]["stamps"] == "header.stamp"
    assert rec.metadata["alignment"]["topics"]["/cmd"]["stamps"] == "log_time"
    # a publisher that leaves header.stamp unset (0): the log times are used
    unset = topic("/obs", [0, 10, 20, 30, 40], header_ms=[0, 0, 0, 0, 0], x=[0, 1, 2, 3, 4])
    _, [rec] = build([unset], [cmd])
    assert rec.channel("/obs").data["x"].tolist() == [0, 1, 2, 3, 4]
    assert rec.metadata["alignment"]["topics"]["/obs"]["stamps"] == "log_time (header.stamp unset)"


def test_jittered_stamps():
    rng = np.random.default_rng(0)
    k = np.arange(500)
    t = k * 20.0 + rng.uniform(-3, 3, len(k))  # 50 Hz with +-3 ms jitter
    t[0] = 0.0
    obs = topic("/obs", t, x=k)
    cmd = topic("/cmd", k * 5.0, u=k)  # 200 Hz
    al, [rec] = build([obs], [cmd])
    ticks = rec.channel("/obs").t_ns
    stamps = (t * MS).astype(np.int64)
    expect = np.searchsorted(stamps, ticks, side="right") - 1
    assert np.array_equal(rec.channel("/obs").data["x"], expect)
    assert (ages(rec)["/obs"] >= 0).all() and ages(rec)["/obs"].max() < 0.026
    assert al.period_ns == pytest.approx(20 * MS, abs=0.5 * MS)
    assert len(rec.channel("/cmd").data["u"]) == len(ticks)


def test_default_rate_is_the_slowest_observation_topic():
    a = topic("/a", np.arange(0, 1000, 10), x=np.arange(100))  # 100 Hz
    b = topic("/b", np.arange(0, 1000, 40), y=np.arange(25))  # 25 Hz
    cmd = topic("/cmd", np.arange(0, 1000, 5), u=np.arange(200))  # 200 Hz, an action: not the clock
    al, [rec] = build([a, b], [cmd])
    assert al.period_ns == 40 * MS
    assert rec.sample_period_s == pytest.approx(0.04)
    assert "/b" in rec.metadata["alignment"]["clock"]


def test_a_gap_splits_the_recording_into_segments():
    t = np.r_[np.arange(0, 500, 10), np.arange(1000, 1500, 10)]  # silent from 490 to 1000 ms
    obs = topic("/obs", t, x=np.arange(len(t)))
    cmd = topic("/cmd", np.arange(0, 1500, 10), u=np.arange(150))
    al, recs = build([obs], [cmd], rate_hz=100)
    assert [r.path for r in recs] == [f"f.mcap{SEGMENT}1", f"f.mcap{SEGMENT}2"]
    first, second = (r.channel("/obs") for r in recs)
    assert first.t_ns[-1] == 490 * MS and second.t_ns[0] == 1000 * MS  # nothing held across the gap
    assert ages(recs[0])["/obs"].max() == 0 and ages(recs[1])["/obs"].max() == 0
    segs = recs[0].metadata["alignment"]["segments"]
    assert [s["ticks"] for s in segs] == [50, 50]
    assert segs[0]["ends_at"].startswith("/obs silent 0.51 s")
    assert recs[1].metadata["segment"] == {"index": 2, "of": 2}
    assert split_segment(recs[1].path) == ("f.mcap", 2) and split_segment("f.mcap") == ("f.mcap", None)
    # a longer gap limit bridges it
    _, one = build([obs], [cmd], rate_hz=100, gap_periods=100)
    assert len(one) == 1 and ages(one[0])["/obs"].max() == pytest.approx(0.5)


def test_ticks_before_every_topic_has_a_value_are_dropped():
    obs = topic("/obs", np.arange(0, 300, 10), x=np.arange(30))
    cmd = topic("/cmd", np.arange(95, 300, 10), u=np.arange(21))  # first command at 95 ms
    _, [rec] = build([obs], [cmd], rate_hz=100)
    assert rec.channel("/obs").t_ns[0] == 95 * MS  # the clock starts at the latest first stamp
    assert rec.channel("/obs").data["x"][0] == 9
    assert rec.channel("/cmd").data["u"][0] == 0


def test_array_columns_become_one_field():
    obs = topic("/js", np.arange(0, 100, 10), **{"position[0]": np.arange(10), "position[1]": -np.arange(10),
                                                  "effort": np.ones(10)})
    cmd = topic("/cmd", np.arange(0, 100, 10), **{"data[0]": np.arange(10)})
    _, [rec] = build([obs], [cmd], rate_hz=100)
    ch = rec.channel("/js")
    assert [(f.name, f.shape) for f in ch.spec.fields] == [("position", (2,)), ("effort", ())]
    assert ch.matrix()[3].tolist() == [3, -3, 1]
    assert rec.channel("/cmd").spec.fields[0].shape == (1,)


def test_too_little_data_is_one_line():
    obs = topic("/obs", [0], x=[1])
    cmd = topic("/cmd", [0, 10], u=[1, 2])
    with pytest.raises(RecordingError, match="no rate.*give --rate"):
        build([obs], [cmd])
    with pytest.raises(RecordingError, match="no stretch of 2 ticks"):
        build([obs], [cmd], rate_hz=100)
    with pytest.raises(ValueError, match="both the observations and the actions"):
        Source(("/a.x",), ("/a.y",))
