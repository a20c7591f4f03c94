"""Training on MCAP files this project did not write: JSON-encoded topics at their own rates (the plain ``mcap``
writer, a JSON schema, no worldmodel metadata record), from a damped pendulum integrated with scipy; ``train
--obs ... --action ... --rate``, then ``evaluate``, ``rollout``, ``whatif`` and ``monitor`` on the same files without
the flags (the checkpoint keeps the field paths and the clock)."""

import json

import numpy as np
import pytest
from mcap.writer import Writer
from scipy.integrate import solve_ivp

from plants.recording import foreign
from plants.recording.foreign.resample import read_foreign

from conftest import worldmodel

JOINT_SCHEMA = {"type": "object", "properties": {
    "header": {"type": "object", "properties": {"stamp": {"type": "object", "properties": {
        "sec": {"type": "integer"}, "nanosec": {"type": "integer"}}}, "frame_id": {"type": "string"}}},
    "name": {"type": "array", "items": {"type": "string"}},
    "position": {"type": "array", "items": {"type": "number"}},
    "velocity": {"type": "array", "items": {"type": "number"}}}}
COMMAND_SCHEMA = {"type": "object", "properties": {"data": {"type": "array", "items": {"type": "number"}}}}
EPOCH_NS = 1_700_000_000 * 10**9
TINY = ["--steps", "4", "--batch", "2", "--seq", "16", "--deter", "16", "--hidden", "16", "--stoch", "4",
        "--classes", "4", "--warmup", "1",
        "--validate-every", "4", "--context", "8", "--quiet"]
OBS = ["/joint_states.position", "/joint_states.velocity"]
needs_decode = pytest.mark.skipif(not hasattr(foreign, "decode"), reason="plants.recording.foreign.decode is not "
                                                                         "merged yet")


def pendulum(seed: int, seconds: float = 8.0):
    """A damped pendulum driven by a torque that changes every 0.25 s: (command times s, torques, sample times s
    (50 Hz with 2 ms jitter), angle, angular velocity)."""
    rng = np.random.default_rng(seed)
    t_cmd = np.arange(0, seconds, 0.05)  # commands at 20 Hz, a new level every 5th
    u = np.repeat(rng.uniform(-2, 2, len(t_cmd) // 5 + 1), 5)[:len(t_cmd)]
    t_obs = np.clip(np.arange(0, seconds, 0.02) + rng.uniform(-0.002, 0.002, int(seconds / 0.02)), 0, None)

    def rhs(t, s):
        torque = u[min(int(t / 0.05), len(u) - 1)]
        return [s[1], -9.81 * np.sin(s[0]) - 0.3 * s[1] + torque]

    sol = solve_ivp(rhs, (0, seconds), [rng.uniform(-1, 1), 0.0], t_eval=np.sort(t_obs), max_step=0.01)
    return t_cmd, u, np.sort(t_obs), sol.y[0], sol.y[1]


def write_json_mcap(path, seed: int) -> None:
    """One pendulum episode as a JSON-encoded MCAP file: /joint_states (sensor_msgs/JointState-like, header
    stamps, logged 1 ms after them) at 50 Hz, /cmd (std_msgs/Float64MultiArray-like) at 20 Hz."""
    t_cmd, u, t_obs, theta, omega = pendulum(seed)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        js = w.register_channel("/joint_states", "json", w.register_schema("JointState", "jsonschema",
                                                                           json.dumps(JOINT_SCHEMA).encode()))
        cmd = w.register_channel("/cmd", "json", w.register_schema("Float64MultiArray", "jsonschema",
                                                                   json.dumps(COMMAND_SCHEMA).encode()))
        events = [(EPOCH_NS + int(t * 1e9), cmd, {"data": [float(v)]}) for t, v in zip(t_cmd, u)]
        for t, a, b in zip(t_obs, theta, omega):
            stamp = EPOCH_NS + int(t * 1e9)
            msg = {"header": {"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9}, "frame_id": ""},
                   "name": ["hinge"], "position": [float(a)], "velocity": [float(b)]}
            events.append((stamp + 1_000_000, js, msg))
        for n, (t, ch, msg) in enumerate(sorted(events, key=lambda e: e[0])):
            w.add_message(ch, log_time=t, data=json.dumps(msg).encode(), publish_time=t, sequence=n)
        w.finish()


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("foreign")
    data = root / "bags"
    data.mkdir()
    for i in range(4):
        write_json_mcap(data / f"episode-{i}.mcap", seed=i)
    return root, data


def test_foreign_file_without_field_paths_is_one_line(bags, tmp_path):
    root, data = bags
    res = worldmodel("train", data, "--out", tmp_path / "run", *TINY)
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert "no worldmodel metadata record" in lines[0] and "--obs and --action" in lines[0]
    assert f"worldmodel info {data / 'episode-0.mcap'}" in lines[0]
    res = worldmodel("train", data, "--out", tmp_path / "run", "--obs", *OBS, *TINY)
    assert res.returncode == 1 and "--action" in res.stderr and "worldmodel info" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


@pytest.fixture(scope="module")
def trained(bags):
    root, data = bags
    env = {"WORLDMODEL_CACHE": str(root / "cache")}
    res = worldmodel("train", data, "--out", root / "run", "--obs", *OBS, "--action", "/cmd.data", "--rate", "50",
                     "--validation-fraction", "0.25", *TINY, env=env)
    assert res.returncode == 0, res.stderr
    return root, data, env


@needs_decode
def test_checkpoint_keeps_the_field_paths_and_the_clock(trained):
    import torch

    root, data, env = trained
    state = torch.load(root / "run" / "checkpoint.pt", map_location="cpu", weights_only=False)
    cfg = state["config"]["data"]
    assert list(cfg["obs"]) == OBS and list(cfg["action"]) == ["/cmd.data"] and cfg["rate_hz"] == 50
    assert state["data"]["obs_topics"] == ["/joint_states"]
    assert state["data"]["columns"] == [["/joint_states", "position", 1], ["/joint_states", "velocity", 1]]


@needs_decode
def test_default_clock_is_stored_too(bags, tmp_path):
    import torch

    root, data = bags
    res = worldmodel("train", data, "--out", tmp_path / "run", "--obs", *OBS, "--action", "/cmd.data", *TINY)
    assert res.returncode == 0, res.stderr
    state = torch.load(tmp_path / "run" / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert state["config"]["data"]["rate_hz"] == pytest.approx(50, rel=0.02)  # /joint_states' median rate


@needs_decode
def test_evaluate_rollout_whatif_monitor_without_the_flags(trained, tmp_path):
    root, data, env = trained
    ckpt = root / "run"
    res = worldmodel("evaluate", ckpt, data, "--out", tmp_path / "report", "--context", "8", "--horizon", "5",
                     "--samples", "2", "--min-runs", "1", "--quiet", env=env)
    assert res.returncode == 0, res.stderr
    report = json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert "world_model" in json.dumps(report)
    res = worldmodel("rollout", ckpt, data, "--out", tmp_path / "r.rrd", "--horizon", "5", "--every", "5", "--samples", "2",
                     "--quiet", env=env)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "r.rrd").stat().st_size > 0
    res = worldmodel("whatif", ckpt, data / "episode-1.mcap", "--out", tmp_path / "w.rrd", "--at", "20",
                     "--horizon", "5", "--samples", "2", "--quiet", env=env)
    assert res.returncode == 0, res.stderr
    res = worldmodel("monitor", ckpt, data / "episode-2.mcap", data / "episode-3.mcap", "--out", tmp_path / "mon",
                     "--calibration-data", data, "--false-alarm-rate", "0.01", "--quiet", env=env)  # tiny data
    assert res.returncode == 0, res.stderr
    alarms = json.loads((tmp_path / "mon" / "alarms.json").read_text())
    aligned = [read_foreign(data / f"episode-{i}.mcap", OBS, ["/cmd.data"], 50)[0] for i in (2, 3)]
    assert [r["steps"] for r in alarms["runs"]] == [len(r.channel("/cmd")) for r in aligned]
    assert 390 < len(aligned[0].channel("/cmd")) < 400  # 8 s at 50 Hz, from the later first stamp to the earlier last
    res = worldmodel("monitor", ckpt, data / "episode-2.mcap", "--follow", "--out", tmp_path / "mon2", "--quiet",
                     "--idle-timeout", "1", env=env)  # a finished file followed: the same steps (growing ones:
    assert res.returncode == 0, res.stderr  # tests/test_follow_foreign.py)
    followed = json.loads((tmp_path / "mon2" / "alarms.json").read_text())
    assert [r["steps"] for r in followed["runs"]] == [alarms["runs"][0]["steps"]]


@needs_decode
def test_info_says_what_was_aligned_and_held(bags):
    root, data = bags
    f = data / "episode-0.mcap"
    res = worldmodel("info", f, "--obs", *OBS, "--action", "/cmd.data", "--rate", "50", "--json")
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)[str(f)]
    assert summary["rate_hz"] == 50 and len(summary["segments"]) == 1
    cmd = summary["topics"]["/cmd"]
    # commands at 20 Hz on a 50 Hz clock: 3 of every 5 ticks hold the command of the tick before
    assert cmd["role"] == "action" and cmd["held_share"] == pytest.approx(0.6, abs=0.02)
    assert cmd["age_max_s"] < 0.05 + 1e-6 and cmd["messages"] == 160
    res = worldmodel("info", f, "--obs", *OBS, "--action", "/cmd.data")
    assert res.returncode == 0, res.stderr
    assert "the median rate of the slowest observation topic /joint_states" in res.stdout
    assert "hold the previous tick's value" in res.stdout


@needs_decode
def test_a_gap_in_a_real_file_gives_segments_with_their_own_names(tmp_path):
    from mcap.reader import make_reader

    from plants.recording import read_many
    from plants.recording.foreign.resample import Source
    from worldmodel.config import DataConfig
    from worldmodel.data.loader import read_run, read_runs

    whole, gapped = tmp_path / "whole.mcap", tmp_path / "gapped.mcap"
    write_json_mcap(whole, seed=5)
    with open(whole, "rb") as f, open(gapped, "wb") as g:  # /joint_states silent from 3 to 4 s
        w = Writer(g)
        w.start(profile="", library="test")
        reader = make_reader(f)
        ids = {}
        for schema, channel, m in reader.iter_messages():
            if channel.topic not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.topic] = w.register_channel(channel.topic, channel.message_encoding, sid)
            if channel.topic == "/joint_states" and 3e9 <= m.log_time - EPOCH_NS < 4e9:
                continue
            w.add_message(ids[channel.topic], log_time=m.log_time, data=m.data, publish_time=m.publish_time)
        w.finish()
    src = Source(tuple(OBS), ("/cmd.data",), 50.0)
    runs = read_many([gapped, whole], source=src)
    assert [r.path for r in runs] == [f"{gapped}#segment-1", f"{gapped}#segment-2", str(whole)]
    assert [r.path for r in read_many([gapped, whole], source=src)] == [r.path for r in runs]  # from the cache
    assert runs[0].channel("/joint_states").t_s[-1] < 3.0 < 4.0 <= runs[1].channel("/joint_states").t_s[0]
    assert len(read_many([whole], source=Source(tuple(OBS), ("/cmd.data",), 25.0))[0].channel("/cmd")) < \
        len(runs[2].channel("/cmd")) / 1.9  # another clock is another cache entry
    cfg = DataConfig(obs=tuple(OBS), action=("/cmd.data",), rate_hz=50.0)
    assert len(read_runs([gapped], cfg)) == 2
    [second] = read_run(f"{gapped}#segment-2", cfg)
    assert second.metadata["segment"] == {"index": 2, "of": 2}
