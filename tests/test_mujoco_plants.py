"""Rigid-body plants (dm_control, Gymnasium) recorded to MCAP: equality with the simulators stepped directly,
restorable physics, generic tools, determinism across workers and shards, every plant, and bad input."""

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, rerun_cli
from plants.mujoco import exploration, opengl, plants as mp, scene, simulators
from plants.recording import foxglove
from plants.recording import read

from dm_control import suite  # noqa: E402  (after plants.mujoco.opengl, which picks MUJOCO_GL)
import gymnasium  # noqa: E402
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms  # noqa: E402
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

SEED = 3


def foreign_messages(path, topic):
    """(log_time, data) of one channel, read with the plain mcap reader."""
    with open(path, "rb") as f:
        return [(m.log_time, m.data) for _, c, m in make_reader(f).iter_messages(topics=[topic])]


@pytest.fixture(scope="module")
def cartpole(tmp_path_factory):
    out = tmp_path_factory.mktemp("cartpole")
    summaries = mp.run_campaign("dmc:cartpole-swingup", out, runs=2, steps=40, seed=SEED)
    return out, summaries


@pytest.fixture(scope="module")
def walker(tmp_path_factory):
    out = tmp_path_factory.mktemp("walker")
    mp.run_campaign("dmc:walker-walk", out, runs=1, steps=30, seed=SEED, policy="ou")
    return out


def test_recording_equals_dm_control_stepped_directly(cartpole):
    out, summaries = cartpole
    rec = read(out / "run-00001.mcap")  # the second episode of its worker: the environment was reused
    meta = rec.metadata
    obs, act, rew, phys = (rec.channel(t) for t in ("/obs", "/action", "/reward", "/physics"))
    assert meta["plant"] == "dmc:cartpole-swingup" and meta["steps"] == 40 == len(obs)
    # the actions are the episode's own draws from SeedSequence(seed, spawn_key=(1,))
    env_seed, rng = mp.episode_seeds(SEED, 1)
    assert meta["episode_seed"] == env_seed
    space = exploration.ActionSpace((1,), (-1.0,), (1.0,))
    np.testing.assert_array_equal(act.data["action"], exploration.actions(exploration.PolicyConfig(), space, 40, rng))

    env = suite.load("cartpole", "swingup", task_kwargs={"random": env_seed})
    ts = env.reset()
    tf = [FrameTransforms.FromString(d) for _, d in foreign_messages(out / "run-00001.mcap", "/tf")]
    returns = 0.0
    for k in range(40):
        if k:
            ts = env.step(act.data["action"][k - 1])
            assert rew.data["reward"][k] == ts.reward and rew.data["discount"][k] == ts.discount
            returns += ts.reward
        for key, value in ts.observation.items():
            np.testing.assert_array_equal(obs.data[key][k], value)
        d = env.physics.data
        np.testing.assert_array_equal(phys.data["qpos"][k], d.qpos)
        np.testing.assert_array_equal(phys.data["qvel"][k], d.qvel)
        np.testing.assert_array_equal(phys.data["xpos"][k], d.xpos[1:])
        np.testing.assert_array_equal(phys.data["xquat"][k], d.xquat[1:])
        assert phys.t_ns[k] == round(d.time * 1e9) and phys.data["time"][k] == d.time
        frames = tf[k].transforms
        assert [t.child_frame_id for t in frames] == ["cart", "pole_1"] and {t.parent_frame_id for t in frames} == {
            "world"}
        assert frames[0].timestamp.ToNanoseconds() == phys.t_ns[k]
        for b, t in enumerate(frames, start=1):
            assert [t.translation.x, t.translation.y, t.translation.z] == d.xpos[b].tolist()
            assert [t.rotation.w, t.rotation.x, t.rotation.y, t.rotation.z] == d.xquat[b].tolist()  # xyzw on file
    assert rew.data["reward"][0] == 0.0 and summaries[1]["return"] == pytest.approx(returns, rel=1e-12)
    assert act.spec.extra_value("action_minimum") == [-1.0] and act.spec.extra_value("action_maximum") == [1.0]


def test_gym_recording_equals_gymnasium_stepped_directly(tmp_path):
    summaries = mp.run_campaign("gym:CartPole-v1", tmp_path, runs=1, steps=200, seed=SEED, policy="repeat")
    rec = read(tmp_path / "run-00000.mcap")
    n = rec.metadata["steps"]
    assert n < 200 and summaries[0]["steps"] == n and rec.metadata["terminated_early"]  # the pole fell
    assert rec.metadata["termination"] == {"reason": "terminated", "sample": n - 1}
    assert [(e["kind"], e["name"]) for e in rec.events] == [("termination", "terminated")]
    env = gymnasium.make("CartPole-v1")
    o, _ = env.reset(seed=rec.metadata["episode_seed"])
    acts = rec.channel("/action").data["action"]
    assert set(np.unique(acts)) <= {0.0, 1.0} and np.all(acts[1:8:4] == acts[0:8:4])  # repeat 4
    for k in range(n):
        if k:
            o, r, term, trunc, _ = env.step(int(acts[k - 1, 0]))
            assert rec.channel("/reward").data["reward"][k] == r
        np.testing.assert_array_equal(rec.channel("/obs").data["observation"][k], o)
        np.testing.assert_array_equal(rec.channel("/physics").data["state"][k], env.unwrapped.state)
    assert term and rec.channel("/reward").data["discount"][-1] == 0.0
    assert rec.channel("/obs").data["observation"].dtype == np.float32
    assert rec.channel("/obs").t_ns[1] == 20_000_000  # tau = 0.02 s


def test_restored_physics_reproduces_the_body_poses(walker):
    path = walker / "run-00000.mcap"
    rec = read(path)
    phys = rec.channel("/physics")
    tf = [FrameTransforms.FromString(d) for _, d in foreign_messages(path, "/tf")]
    env = suite.load("walker", "walk", task_kwargs={"random": 12345})  # a fresh physics in another state
    env.reset()
    p = env.physics
    assert not np.allclose(p.data.qpos, phys.data["qpos"][20])
    for k in (0, 7, 20, 29):
        p.data.qpos[:] = phys.data["qpos"][k]
        p.data.qvel[:] = phys.data["qvel"][k]
        p.forward()
        poses = np.array([[t.translation.x, t.translation.y, t.translation.z, t.rotation.w, t.rotation.x,
                           t.rotation.y, t.rotation.z] for t in tf[k].transforms])
        np.testing.assert_allclose(p.data.xpos[1:], poses[:, :3], rtol=0, atol=1e-12)
        np.testing.assert_allclose(p.data.xquat[1:], poses[:, 3:], rtol=0, atol=1e-12)
    assert [t.child_frame_id for t in tf[0].transforms] == rec.metadata["bodies"]


def test_walker_height_is_shape_one_and_ou_is_bounded_and_correlated(walker):
    rec = read(walker / "run-00000.mcap")
    obs = rec.channel("/obs")
    assert obs.data["height"].shape == (30, 1) and obs.data["orientations"].shape == (30, 14)
    assert rec.metadata["observations"]["height"] == [1]
    a = rec.channel("/action").data["action"]
    assert a.shape == (30, 6) and np.all(np.abs(a) <= 1.0)
    assert rec.metadata["policy"] == "ou" and rec.metadata["policy_params"] == {"theta": 0.15, "sigma": 0.3}


def test_rerun_checks_and_converts_to_transform_entities(cartpole, tmp_path):
    out, _ = cartpole
    path = out / "run-00000.mcap"
    res = subprocess.run([rerun_cli(), "mcap", "check", str(path)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "/tf" in res.stdout and "/obs" in res.stdout
    rrd = tmp_path / "cartpole.rrd"
    res = subprocess.run([rerun_cli(), "mcap", "convert", str(path), "-o", str(rrd)], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    printed = subprocess.run([rerun_cli(), "rrd", "print", "-vvv", str(rrd)], capture_output=True, text=True,
                             timeout=120).stdout
    for component in ("Transform3D:translation", "Transform3D:quaternion", "Transform3D:child_frame",
                      "Transform3D:parent_frame"):
        assert component in printed
    assert "[pole_1]" in printed and "[world]" in printed  # child and parent frames of the rows
    assert 'Struct("position"' in printed or '"position"' in printed  # the numeric channels decode by field


def _arrays(folder):
    out = {}
    for f in sorted(Path(folder).glob("run-*.mcap")):
        rec = read(f)
        out[f.name] = {(t, k): v for t, c in rec.channels.items() for k, v in c.data.items()}
        out[f.name]["tf"] = [d for _, d in foreign_messages(f, "/tf")]
    return out


def test_same_seed_same_arrays_whatever_workers_and_shards(tmp_path):
    kw = dict(runs=4, steps=15, seed=7, policy="repeat")
    one = mp.run_campaign("dmc:reacher-easy", tmp_path / "one", workers=1, **kw)
    two = mp.run_campaign("dmc:reacher-easy", tmp_path / "two", workers=2, **kw)
    mp.run_campaign("dmc:reacher-easy", tmp_path / "sharded", shard=(1, 2), **kw)
    s0 = mp.run_campaign("dmc:reacher-easy", tmp_path / "sharded", shard=(0, 2), **kw)
    assert [s["index"] for s in s0] == [0, 2] and one == two
    a, b, c = _arrays(tmp_path / "one"), _arrays(tmp_path / "two"), _arrays(tmp_path / "sharded")
    assert list(a) == list(b) == list(c) == [f"run-0000{i}.mcap" for i in range(4)]
    for name in a:
        for key in a[name]:
            if key == "tf":
                assert a[name][key] == b[name][key] == c[name][key]
            else:
                np.testing.assert_array_equal(a[name][key], b[name][key])
                np.testing.assert_array_equal(a[name][key], c[name][key])
    # the reacher's target moves per episode: the geometry record follows it
    g = [read(tmp_path / "one" / f"run-0000{i}.mcap").channel("/geometry") for i in range(2)]
    assert not np.array_equal(g[0].data["geom_pos"], g[1].data["geom_pos"])
    other = _arrays(mp.run_campaign("dmc:reacher-easy", tmp_path / "other", **{**kw, "seed": 8}) and
                    tmp_path / "other")
    assert not np.array_equal(other["run-00000.mcap"][("/obs", "position")], a["run-00000.mcap"][("/obs", "position")])
    assert not np.array_equal(a["run-00000.mcap"][("/action", "action")], a["run-00001.mcap"][("/action", "action")])


@pytest.mark.parametrize("plant", [f"dmc:{p}" for p in simulators.PLANTS_DMC]
                         + [f"gym:{p}" for p in simulators.PLANTS_GYM])
def test_every_plant_records_a_short_episode(plant, tmp_path):
    summaries = mp.run_campaign(plant, tmp_path, runs=1, steps=5, seed=1)
    rec = read(tmp_path / "run-00000.mcap")
    meta, n = rec.metadata, summaries[0]["steps"]
    assert meta["plant"] == plant and meta["steps"] == n and meta["terminated_early"] == (n < 5)
    assert meta["observation_channels"] == ["/obs"] and meta["action_channels"] == ["/action"]
    assert meta["reward_channels"] == ["/reward"] and meta["state_channels"] == ["/physics"]
    for topic in ("/obs", "/action", "/reward", "/physics"):
        assert len(rec.channel(topic)) == n
    assert {f.name for f in rec.channel("/obs").spec.fields} == set(meta["observations"])
    for key, shape in meta["observations"].items():
        assert rec.channel("/obs").data[key].shape == (n, *shape)
    assert set(meta["versions"]) >= {"python", "numpy", "mujoco", "dm_control", "gymnasium", "plants"}
    if plant.startswith("dmc:"):
        assert meta["family"] == "dmc" and meta["transform_channels"] == ["/tf"]
        assert rec.message_counts["/tf"] == n and rec.message_counts["/scene"] == 1
        assert rec.schemas["/tf"] == "foxglove.FrameTransforms" and rec.schemas["/scene"] == "foxglove.SceneUpdate"
        assert rec.channel("/physics").data["xpos"].shape == (n, meta["model"]["nbody"] - 1, 3)
        dt = meta["sample_period_s"]
        np.testing.assert_allclose(np.diff(rec.channel("/physics").data["time"]), dt, rtol=1e-9)
    else:
        assert meta["family"] == "gym" and "/tf" not in rec.message_counts and meta["env_id"] == plant[4:]
    if plant == "dmc:walker-walk":
        assert rec.channel("/obs").data["height"].shape == (n, 1)


def test_scene_and_geometry_describe_the_model(cartpole):
    path = cartpole[0] / "run-00000.mcap"
    [(t, data)] = foreign_messages(path, "/scene")
    update = SceneUpdate.FromString(data)
    assert t == 0 and [e.frame_id for e in update.entities] == ["world", "cart", "pole_1"]
    cart = update.entities[1]
    assert [(c.size.x, c.size.y, c.size.z) for c in cart.cubes] == [pytest.approx((0.4, 0.3, 0.2))]
    pole = update.entities[2]  # a capsule: a cylinder and two end spheres
    assert len(pole.cylinders) == 1 and len(pole.spheres) == 2 and pole.cylinders[0].size.z == pytest.approx(1.0)
    geo = read(path).channel("/geometry")
    geoms = geo.spec.extra_value("geoms")
    assert [g["name"] for g in geoms] == ["floor", "rail1", "rail2", "cart", "pole_1"]
    assert [g["type"] for g in geoms] == ["plane", "capsule", "capsule", "box", "capsule"]
    assert geoms[3]["body"] == "cart" and geoms[3]["size"] == pytest.approx([0.2, 0.15, 0.1])
    assert len(geo) == 1 and geo.data["geom_size"].shape == (1, 5, 3)


def test_frame_transforms_bytes_parse_for_every_timestamp_length():
    t = np.array([0, 5, 127, 128, 16_384, 10_000_000, 999_999_999, 10**9, 10**9 + 1, 130 * 10**9 + 20_000_000])
    rng = np.random.default_rng(0)
    xpos, xquat = rng.normal(size=(len(t), 3, 3)), rng.normal(size=(len(t), 3, 4))
    xpos[0, 0] = 0.0  # explicit zeros are valid protobuf
    names = ["a", "body_7", "x" * 200]
    for k, data in enumerate(foxglove.frame_transforms(t, names, xpos, xquat)):
        msg = FrameTransforms.FromString(data)
        assert [m.child_frame_id for m in msg.transforms] == names
        for b, m in enumerate(msg.transforms):
            assert m.timestamp.ToNanoseconds() == t[k] and m.parent_frame_id == "world"
            assert [m.translation.x, m.translation.y, m.translation.z] == xpos[k, b].tolist()
            assert [m.rotation.w, m.rotation.x, m.rotation.y, m.rotation.z] == xquat[k, b].tolist()


def test_png_fallback_encoder_decodes():
    from PIL import Image

    img = np.random.default_rng(1).integers(0, 256, size=(9, 13, 3), dtype=np.uint8)
    np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(scene.png_bytes(img)))), img)


def test_policies():
    box = exploration.ActionSpace((2,), (-1.0, 0.0), (1.0, 4.0))
    rng = np.random.default_rng

    def lag1(a):
        return np.corrcoef(a[:-1, 0], a[1:, 0])[0, 1]

    uni = exploration.actions(exploration.PolicyConfig("uniform"), box, 4000, rng(0))
    rep = exploration.actions(exploration.PolicyConfig("repeat", repeat=5), box, 4000, rng(0))
    ou = exploration.actions(exploration.PolicyConfig("ou", theta=0.1, sigma=0.2), box, 4000, rng(0))
    for a in (uni, rep, ou):
        assert a.shape == (4000, 2) and np.all(a >= [-1, 0]) and np.all(a <= [1, 4])
    assert abs(lag1(uni)) < 0.1 and lag1(ou) > 0.8 and abs(ou[:, 1].mean() - 2.0) < 0.5
    assert np.all(rep[0:5] == rep[0]) and not np.all(rep[5] == rep[4])
    disc = exploration.ActionSpace((1,), n=3)
    d = exploration.actions(exploration.PolicyConfig("repeat", repeat=3), disc, 10, rng(0))
    assert set(np.unique(d)) <= {0.0, 1.0, 2.0} and np.all(d[:3] == d[0])
    with pytest.raises(ValueError, match="policy 'ou' needs a continuous"):
        exploration.actions(exploration.PolicyConfig("ou"), disc, 10, rng(0))
    with pytest.raises(ValueError, match="unknown policy"):
        exploration.PolicyConfig("brownian")


def test_benchmarking_list_matches_dm_control():
    assert simulators.DMC_BENCHMARKING == tuple(f"{d}-{t}" for d, t in suite.BENCHMARKING)
    assert set(simulators.PLANTS_DMC) <= set(simulators.DMC_BENCHMARKING)


@pytest.mark.parametrize("name", ["dmc:cartpole-nope", "dmc:nope-run", "gym:Nope-v0", "cartpole", "dmc:"])
def test_unknown_plants_list_the_valid_ones(name):
    with pytest.raises(ValueError) as info:
        simulators.parse_plant(name)
    msg = str(info.value)
    assert "\n" not in msg and repr(name) in msg and "dmc:cartpole-swingup" in msg and "gym:Pendulum-v1" in msg


def test_parse_plant_accepts_both_families():
    assert simulators.parse_plant("dmc:ball_in_cup-catch") == simulators.Plant("dmc", "ball_in_cup", "catch")
    assert simulators.parse_plant("gym:Acrobot-v1").env_id == "Acrobot-v1"
    assert simulators.parse_plant("cheetah-run").name == "dmc:cheetah-run"


def test_bad_campaign_input_writes_nothing(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(ValueError, match=r"policy 'ou' needs a continuous \(Box\) action space; gym:CartPole-v1 "
                                         r"has Discrete\(2\)"):
        mp.run_campaign("gym:CartPole-v1", out, runs=2, steps=10, seed=0, policy="ou")
    with pytest.raises(ValueError, match="steps must be an integer >= 1"):
        mp.run_campaign("dmc:cartpole-swingup", out, runs=2, steps=0, seed=0)
    with pytest.raises(ValueError, match="unknown policy"):
        mp.run_campaign("dmc:cartpole-swingup", out, runs=2, steps=5, seed=0, policy="sine")
    if opengl._USER_GL is None:  # this process loaded dm_control with the MUJOCO_GL=disable that plants chose
        with pytest.raises(RuntimeError, match="--pixels: dm_control was already loaded without OpenGL"):
            mp.run_campaign("dmc:cartpole-swingup", out, runs=2, steps=5, seed=0, pixels=True)
    with pytest.raises(ValueError, match="--pixels records dm_control cameras"):
        mp.run_campaign("gym:Pendulum-v1", out, runs=2, steps=5, seed=0, pixels=True)
    assert not out.exists()


def test_existing_recordings_are_not_replaced(cartpole):
    out, _ = cartpole
    before = (out / "run-00000.mcap").read_bytes()
    with pytest.raises(FileExistsError, match="already exists"):
        mp.run_campaign("dmc:cartpole-swingup", out, runs=2, steps=40, seed=99)
    assert (out / "run-00000.mcap").read_bytes() == before


def _python(code: str, env: dict) -> subprocess.CompletedProcess:
    env = {k: v for k, v in {**os.environ, **env}.items() if v is not None}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180, env=env,
                          cwd=ROOT)


def test_pixels_without_an_opengl_backend_fail_before_writing(tmp_path):
    code = f"""
import ctypes.util
ctypes.util.find_library = lambda name: None      # a machine without libEGL and libOSMesa
from plants.mujoco import plants as mp
try:
    mp.run_campaign("dmc:cartpole-swingup", {str(tmp_path / 'px')!r}, runs=2, steps=5, seed=0, pixels=True)
except RuntimeError as exc:
    print("ERROR", exc)
"""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180, env=env,
                         cwd=ROOT)
    assert f"ERROR {opengl.NO_GL}" in res.stdout, res.stdout + res.stderr
    assert "GLFW" not in res.stderr and not (tmp_path / "px").exists()
    res = _python(code.replace("ctypes.util.find_library = lambda name: None", "pass"), {"MUJOCO_GL": "disable"})
    assert "ERROR --pixels needs an OpenGL backend (EGL or OSMesa); MUJOCO_GL=disable" in res.stdout, res.stderr


def test_proprioception_needs_no_opengl_and_prints_no_glfw_warning(tmp_path):
    code = f"""
import os
from plants.mujoco import plants as mp
mp.run_campaign("dmc:cheetah-run", {str(tmp_path)!r}, runs=1, steps=3, seed=0)
print("MUJOCO_GL", os.environ["MUJOCO_GL"])
"""
    res = _python(code, {"MUJOCO_GL": None, "DISPLAY": None})
    assert "MUJOCO_GL disable" in res.stdout, res.stdout + res.stderr
    assert res.stderr.strip() == "", res.stderr  # no GLFW probing, no absl notes
    assert read(tmp_path / "run-00000.mcap").metadata["steps"] == 3


def test_pixels_are_recorded_where_opengl_works(tmp_path):
    code = f"""
from plants.mujoco import plants as mp
try:
    mp.run_campaign("dmc:cartpole-swingup", {str(tmp_path)!r}, runs=1, steps=4, seed=0, pixels=True, image_size=32)
    print("OK")
except RuntimeError as exc:
    print("ERROR", exc)
"""
    res = _python(code, {"MUJOCO_GL": None, "PYOPENGL_PLATFORM": None})
    if "ERROR --pixels" in res.stdout:
        pytest.skip(f"no working OpenGL backend here: {res.stdout.strip()}")
    assert "OK" in res.stdout, res.stdout + res.stderr
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from PIL import Image

    path = tmp_path / "run-00000.mcap"
    rec = read(path)
    assert rec.message_counts["/camera"] == 4 and rec.metadata["image_channels"] == ["/camera"]
    assert rec.metadata["pixels"]["camera"] == "fixed"
    frames = [CompressedImage.FromString(d) for _, d in foreign_messages(path, "/camera")]
    img = np.asarray(Image.open(io.BytesIO(frames[0].data)))
    assert frames[0].format == "png" and img.shape == (32, 32, 3) and img.std() > 0


def test_simulator_failure_keeps_the_finished_episodes(tmp_path, monkeypatch):
    steps, calls, real = 10, [0], mp._step

    def nan_in_episode_2(sim, action):
        calls[0] += 1
        if calls[0] == 2 * (steps - 1) + 4:  # episode 2, step 4: a NaN control makes MuJoCo's state invalid
            action = np.full_like(action, np.nan)
        return real(sim, action)

    monkeypatch.setattr(mp, "_step", nan_in_episode_2)
    with pytest.raises(RuntimeError, match=r"^episode 2: simulator failed at step 4: PhysicsError: .*BADCTRL"):
        mp.run_campaign("dmc:cartpole-swingup", tmp_path, runs=4, steps=steps, seed=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run-00000.mcap", "run-00001.mcap"]
    for name in ("run-00000.mcap", "run-00001.mcap"):
        rec = read(tmp_path / name)
        assert not rec.truncated and len(rec.channel("/obs")) == steps and rec.message_counts["/tf"] == steps


def test_metadata_describes_the_run(cartpole):
    meta = read(cartpole[0] / "run-00000.mcap").metadata
    assert meta["family"] == "dmc" and (meta["domain"], meta["task"]) == ("cartpole", "swingup")
    assert meta["run_index"] == 0 and meta["campaign_runs"] == 2 and meta["seed"] == SEED
    assert meta["sample_period_s"] == pytest.approx(0.01) and meta["policy"] == "uniform"
    assert meta["action_space"] == {"kind": "box", "shape": [1], "minimum": [-1.0], "maximum": [1.0],
                                    "dtype": "float64"}
    assert meta["observations"] == {"position": [3], "velocity": [2]} and meta["terminated_early"] is False
    assert meta["static_channels"] == ["/geometry", "/scene"] and meta["image_channels"] == []
    assert json.loads(json.dumps(meta)) == meta
