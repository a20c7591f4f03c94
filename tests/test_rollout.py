"""Rollouts and counterfactuals in Rerun files, read back with rerun-sdk's chunk reader: the documented entities
exist, real values are the MCAP's, imagined values are the model's for the same seed, bad input is one line."""

import subprocess

import numpy as np
import pytest
import torch
from rerun.chunk import RrdReader

from conftest import rerun_cli, worldmodel
from plants.reactor import campaign, recording, simulate
from plants.mujoco import plants as mujoco_plants
from plants.recording import read
from plants.reactor.sensors import SensorConfig
from worldmodel import checkpoint, cli
from worldmodel.data import loader as D
from worldmodel.training import trainer as T
from worldmodel.rerun import alarms as A, rollout, writer as W
from worldmodel.config import DataConfig, ModelConfig, RunConfig, TrainConfig

TINY = ModelConfig(deter=32, hidden=32, embed=32, stoch=4, classes=4, encoder_units=32, decoder_units=32)
SENSORS = ("T_K", "Tj_K", "P_kPa", "coolant_flow_L_per_min", "coolant_inlet_K")
C, R, H, K = 8, 5, 10, 4  # context, re-anchoring interval, horizon, samples of the test rollouts


def _train(data, out, obs=()):
    dcfg = DataConfig(obs=obs, validation_fraction=0.25)
    ds = D.load([data], dcfg, seq=24)
    T.train(ds, out, RunConfig(TINY, dcfg, TrainConfig(steps=12, batch=4, seq=24, validate_every=12, warmup=2,
                                                       lr=1e-3, context=8, horizons=(1, 5))),
            progress=False, log=lambda s: None)
    return out / "checkpoint.pt"


@pytest.fixture(scope="module")
def reactor(tmp_path_factory):
    root = tmp_path_factory.mktemp("rollout")
    cfg = simulate.ReactorCampaign(steps=70, sensors=SensorConfig(n_wavelengths=64),
                                   faults=("cooling_failure:20@3",))
    campaign.run_campaign(cfg, root / "data", runs=4, seed=2)
    ckpt = _train(root / "data", root / "model")
    out = root / "roll.rrd"
    res = worldmodel("rollout", ckpt, root / "data", "--out", out, "--context", C, "--every", R, "--horizon", H,
                     "--samples", K, "--quiet")
    assert res.returncode == 0, res.stderr
    model, state = checkpoint.load_model(ckpt)
    ds = D.load([root / "data"], DataConfig(validation_fraction=0.25), seq=24)
    return {"root": root, "ckpt": ckpt, "out": out, "stdout": res.stdout, "model": model, "state": state,
            "run": read(ds.val[0].name), "val": ds.val, "ds": ds}


class Store:
    """An .rrd read back: chunks of the recording by entity path, and the blueprint's views."""

    def __init__(self, path):
        reader = RrdReader(path)
        self.chunks = {}
        for chunk in reader.stream():
            self.chunks.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
        self.views = []
        for chunk in reader.stream(store=reader.blueprints()[0]):
            b = chunk.to_record_batch()
            if "ViewBlueprint:class_identifier" in b.column_names:
                self.views.append((b.column("ViewBlueprint:class_identifier")[0].as_py()[0],
                                   b.column("ViewBlueprint:space_origin")[0].as_py()[0]))

    def rows(self, path, component):
        """(steps (n,), values list) of a temporal component, sorted by step."""
        steps, values = [], []
        for b in self.chunks.get(path, []):
            if component in b.column_names and "step" in b.column_names:
                steps += b.column("step").to_pylist()
                values += b.column(component).to_pylist()
        order = np.argsort(steps, kind="stable")
        return np.asarray(steps)[order], [values[i] for i in order]

    def series(self, path, component="Scalars:scalars"):
        steps, values = self.rows(path, component)
        return steps, np.array(values, dtype=np.float64)

    def static(self, path, component):
        for b in self.chunks.get(path, []):
            if component in b.column_names and "step" not in b.column_names:
                return b.column(component)[0].as_py()
        raise KeyError(f"{path} {component}")

    def tensor(self, path):
        value = self.static(path, "Tensor:data")[0]
        return np.array(value["buffer"], np.float32).reshape(value["shape"])

    def sim_time(self, path):
        for b in self.chunks.get(path, []):
            if "sim_time" in b.column_names:
                return b.column("sim_time").cast("int64").to_numpy()
        raise KeyError(path)


def _observe(model, obs, action):
    first = torch.zeros(1, len(obs), dtype=torch.bool)
    first[0, 0] = True
    with torch.no_grad():
        return model.observe(torch.as_tensor(obs[None], dtype=torch.float32),
                             torch.as_tensor(action[None], dtype=torch.float32), first, mode=True)


def _seeded_imagine(model, states, actions, samples, seed, key):
    torch.manual_seed(int(np.random.SeedSequence([seed, key]).generate_state(1)[0]))
    stacked = {k: torch.cat([s[k] for s in states]) for k in states[0]}
    return model.imagine(stacked, torch.as_tensor(actions, dtype=torch.float32), samples=samples)["obs"].numpy()


def _expected_forecast(model, obs, action, seed=0):
    """Independently: for every anchor a one pass over steps 0..a, the states side by side, one seeded imagine."""
    anchors = np.arange(C - 1, len(obs) - 1, R)
    pred = _observe(model, obs, action)["pred"][0].numpy()
    states = [_observe(model, obs[:a + 1], action[:a + 1])["state"] for a in anchors]
    idx = np.minimum(anchors[:, None] + np.arange(H), len(obs) - 1)
    traj = _seeded_imagine(model, states, action[idx], K, seed, 0)
    traj = np.concatenate([np.broadcast_to(pred[anchors][None, :, None], (K, len(anchors), 1, pred.shape[1])),
                           traj], 2)
    return anchors, np.quantile(traj, [0.1, 0.5, 0.9], axis=0), traj


def test_reactor_file_verifies_and_holds_the_documented_entities(reactor):
    res = subprocess.run([rerun_cli(), "rrd", "verify", str(reactor["out"])], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    s = Store(reactor["out"])
    run = reactor["run"]
    name = run.path.split("/")[-1][:-5]
    assert "99th percentile of KL on 1 validation runs" in reactor["stdout"] and name in reactor["stdout"]
    lanes = W.lanes(H, R)
    expected = [f"/{name}/kl/{k}" for k in ("total", "threshold", "per_variable")]
    expected += [f"/{name}/images/cstr_spectrum/absorbance/{k}" for k in ("real", "reconstructed", "imagined")]
    for f in SENSORS:
        expected += [f"/{name}/signals/cstr_sensors/{f}/real"]
        expected += [f"/{name}/signals/cstr_sensors/{f}/{k}/lane{j}" for k in ("imagined", "spread")
                     for j in range(lanes)]
    missing = [e for e in expected if e not in s.chunks]
    assert not missing, missing
    assert f"/{name}/signals/cstr_sensors/T_K/imagined/lane{lanes}" not in s.chunks
    fault = next(e for e in run.events if e["kind"] == "fault")
    t_ns = run.channel("/cstr/sensors").t_ns
    steps, states = s.rows(f"/{name}/events/0_fault", "StateChange:state")
    assert steps[0] == np.searchsorted(t_ns, round(fault["t_s"] * 1e9)) and "cooling_failure" in states[0][0]
    views = set(s.views)
    for view in (("TimeSeries", f"/{name}/signals/cstr_sensors/T_K"), ("StateTimeline", f"/{name}"),
                 ("TimeSeries", f"/{name}"), ("Tensor", f"/{name}/kl/per_variable"),
                 ("Tensor", f"/{name}/images/cstr_spectrum/absorbance/real"),
                 ("Tensor", f"/{name}/images/cstr_spectrum/absorbance/reconstructed")):
        assert view in views, (view, sorted(views))
    props = s.chunks["/__properties/worldmodel"][0]
    assert '"rerun-sdk": "0.41.0"' in props.column("versions")[0].as_py()[0]
    assert props.column("seed")[0].as_py()[0] == 0


def test_real_values_are_the_mcap_columns(reactor):
    s, run = Store(reactor["out"]), reactor["run"]
    name = run.path.split("/")[-1][:-5]
    sensors = run.channel("/cstr/sensors")
    for f in SENSORS:
        steps, values = s.series(f"/{name}/signals/cstr_sensors/{f}/real")
        np.testing.assert_array_equal(steps, np.arange(len(sensors)))
        np.testing.assert_array_equal(values[:, 0], sensors.data[f])  # float64, bit for bit
    np.testing.assert_array_equal(s.sim_time(f"/{name}/signals/cstr_sensors/T_K/real"), sensors.t_ns)
    spectrum = s.tensor(f"/{name}/images/cstr_spectrum/absorbance/real")
    np.testing.assert_array_equal(spectrum, run.channel("/cstr/spectrum").data["absorbance"].T)


def test_kl_and_imagined_values_are_the_models_for_the_same_seed(reactor):
    s, run, model, state = Store(reactor["out"]), reactor["run"], reactor["model"], reactor["state"]
    name = run.path.split("/")[-1][:-5]
    obs, action = rollout.run_arrays(run, state["data"])
    out = _observe(model, obs, action)
    _, kl = s.series(f"/{name}/kl/total")
    np.testing.assert_allclose(kl[:, 0], out["kl"][0].numpy(), rtol=1e-4, atol=1e-5)
    terms = s.tensor(f"/{name}/kl/per_variable")
    assert terms.shape == (TINY.stoch, len(obs))
    np.testing.assert_allclose(terms.sum(0), kl[:, 0], rtol=1e-4, atol=1e-4)
    val_kl = np.concatenate([_observe(model, e.obs, e.action)["kl"][0].numpy() for e in reactor["val"]])
    _, threshold = s.series(f"/{name}/kl/threshold")
    np.testing.assert_allclose(threshold[:, 0], np.percentile(val_kl, 99), rtol=1e-5)

    anchors, q, traj = _expected_forecast(model, obs, action)
    lanes, o = W.lanes(H, R), 0  # column 0 is T_K
    for j in range(lanes):
        mine = anchors[j::lanes]
        target = (mine[:, None] + np.arange(H + 1)).ravel()
        ok = target < len(obs)
        steps, values = s.series(f"/{name}/signals/cstr_sensors/T_K/imagined/lane{j}")
        np.testing.assert_array_equal(steps, target[ok])
        np.testing.assert_allclose(values, q[:, j::lanes, :, o].reshape(3, -1).T[ok], rtol=1e-5, atol=1e-4)
        _, mean = s.series(f"/{name}/signals/cstr_sensors/T_K/spread/lane{j}", "Measurements:values")
        np.testing.assert_allclose(mean[:, 0], traj.mean(0)[j::lanes, :, o].ravel()[ok], rtol=1e-5, atol=1e-4)
        gaps, _ = s.rows(f"/{name}/signals/cstr_sensors/T_K/imagined/lane{j}", "Clear:is_recursive")
        np.testing.assert_array_equal(gaps, [g for g in mine + H + 1 if g < len(obs)])  # holes between forecasts
    assert not np.allclose(q[0], q[2])  # the band has a width: samples differ


def test_same_seed_same_values_other_seed_other_values(reactor, tmp_path):
    args = ["rollout", str(reactor["ckpt"]), str(reactor["root"] / "data"), "--context", str(C), "--every", str(R),
            "--horizon", str(H), "--samples", str(K), "--quiet", "--threshold", "2.5"]
    assert cli.main(args + ["--out", str(tmp_path / "a.rrd")]) == 0
    assert cli.main(args + ["--out", str(tmp_path / "b.rrd"), "--seed", "1"]) == 0
    name = reactor["run"].path.split("/")[-1][:-5]
    lane = f"/{name}/signals/cstr_sensors/P_kPa/imagined/lane0"
    base, a, b = (Store(p) for p in (reactor["out"], tmp_path / "a.rrd", tmp_path / "b.rrd"))
    np.testing.assert_array_equal(base.series(lane)[1], a.series(lane)[1])
    assert not np.array_equal(a.series(lane)[1], b.series(lane)[1])
    assert np.all(a.series(f"/{name}/kl/threshold")[1] == 2.5)
    assert "--threshold" in a.static(f"/{name}/kl/threshold", "SeriesLines:names")[0]
    ckpt = torch.load(reactor["ckpt"], weights_only=True)
    ckpt["monitor"] = {"threshold": 99.0, "kl_threshold": 7.25}  # the monitor's score threshold is not in nats
    torch.save(ckpt, tmp_path / "monitored.pt")
    assert cli.main(args[:1] + [str(tmp_path / "monitored.pt")] + args[2:-2] + ["--out", str(tmp_path / "m.rrd")]) == 0
    assert np.all(Store(tmp_path / "m.rrd").series(f"/{name}/kl/threshold")[1] == 7.25)


def test_whatif_logs_each_action_sequence_beside_the_record(reactor, tmp_path):
    run, model, state = reactor["run"], reactor["model"], reactor["state"]
    name, at = run.path.split("/")[-1][:-5], 40
    out = tmp_path / "w.rrd"
    res = worldmodel("whatif", reactor["ckpt"], run.path, "--at", at, "--actions", "recorded", "--actions",
                     "const:300", "--actions", "step:+5@2", "--horizon", H, "--samples", K, "--before", 20,
                     "--out", out, "--quiet")
    assert res.returncode == 0, res.stderr
    assert subprocess.run([rerun_cli(), "rrd", "verify", str(out)], capture_output=True).returncode == 0
    s = Store(out)
    steps, real = s.series(f"/{name}/whatif/signals/cstr_sensors/T_K/real")
    np.testing.assert_array_equal(steps, np.arange(at - 20, at + H + 1))
    np.testing.assert_array_equal(real[:, 0], run.channel("/cstr/sensors").data["T_K"][at - 20:at + H + 1])
    obs, action = rollout.run_arrays(run, state["data"])
    out_at = _observe(model, obs[:at + 1], action[:at + 1])
    for label, acts in (("0_recorded", action[at:at + H]), ("1_const_300", np.full((H, 1), 300.0)),
                        ("2_step_plus5_at_2", action[at] + 5.0 * (np.arange(H) >= 2)[:, None])):
        traj = _seeded_imagine(model, [out_at["state"]], acts[None], K, 0, at)[:, 0]
        traj = np.concatenate([np.broadcast_to(out_at["pred"][0, -1].numpy(), (K, 1, obs.shape[1])), traj], 1)
        steps, values = s.series(f"/{name}/whatif/signals/cstr_sensors/T_K/{label}")
        np.testing.assert_array_equal(steps, np.arange(at, at + H + 1))
        np.testing.assert_allclose(values, np.quantile(traj, [0.1, 0.5, 0.9], axis=0)[..., 0].T, rtol=1e-5,
                                   atol=1e-4)
        _, logged = s.series(f"/{name}/whatif/actions/a0/{label}")
        np.testing.assert_allclose(logged[:, 0], acts[:, 0])
    assert ("TimeSeries", f"/{name}/whatif/signals/cstr_sensors/T_K") in s.views


def test_log_alarms_adds_lanes_and_replaces_earlier_alarms(reactor, tmp_path):
    path = tmp_path / "alarms.rrd"
    path.write_bytes(reactor["out"].read_bytes())
    name = reactor["run"].path.split("/")[-1][:-5]
    alarms = [{"start_step": 10, "end_step": 20, "start_min": 1.0, "end_min": 2.0, "score": 3.0, "channels": ["T_K"]},
              {"start_step": 15, "end_step": 30, "start_min": 1.5, "end_min": 3.0, "score": 4.0, "channels": []},
              {"start_step": 40, "end_step": 45, "start_min": 4.0, "end_min": 4.5, "score": 2.0, "channels": ["P"]}]
    A.log_alarms(path, alarms, threshold_series=np.full(70, 4.5))
    s = Store(path)
    steps, states = s.rows(f"/{name}/alarms/lane0", "StateChange:state")
    assert list(steps) == [10, 21, 40, 46] and states[0][0].startswith("alarm, score 3: T_K") and states[1] == [""]
    assert list(s.rows(f"/{name}/alarms/lane1", "StateChange:state")[0]) == [15, 31]  # overlaps: its own lane
    assert np.all(s.series(f"/{name}/alarms/threshold")[1] == 4.5) and len(s.rows(f"/{name}/alarms/log",
                                                                                   "TextLog:text")[0]) == 3
    assert f"/{name}/kl/total" in s.chunks and ("StateTimeline", f"/{name}") in s.views
    A.log_alarms(path, alarms[2:])
    s = Store(path)
    assert list(s.rows(f"/{name}/alarms/lane0", "StateChange:state")[0]) == [40, 46]
    assert f"/{name}/alarms/lane1" not in s.chunks and f"/{name}/alarms/threshold" not in s.chunks
    assert subprocess.run([rerun_cli(), "rrd", "verify", str(path)], capture_output=True).returncode == 0
    A.log_alarms(path, alarms[:1], run="run-99999")  # a run the file did not draw: a tab of its own
    s = Store(path)
    assert list(s.rows("/run-99999/alarms/lane0", "StateChange:state")[0]) == [10, 21]
    assert list(s.rows(f"/{name}/alarms/lane0", "StateChange:state")[0]) == [40, 46]
    assert ("StateTimeline", "/run-99999") in s.views and ("StateTimeline", f"/{name}") in s.views
    with pytest.raises(OSError, match="no such recording"):
        A.log_alarms(tmp_path / "absent.rrd", alarms)


@pytest.fixture(scope="module")
def cartpole(tmp_path_factory):
    root = tmp_path_factory.mktemp("cartpole")
    mujoco_plants.run_campaign("dmc:cartpole-swingup", root / "data", runs=4, steps=40, seed=1)
    return root, _train(root / "data", root / "physics", obs=("/obs", "/physics"))


def test_mujoco_bodies_real_and_imagined_by_forward_kinematics(cartpole, tmp_path):
    root, ckpt = cartpole
    out = tmp_path / "cp.rrd"
    assert cli.main(["rollout", str(ckpt), str(root / "data"), "--runs", "1", "--context", "6", "--every", "4",
                     "--horizon", "6", "--samples", "3", "--out", str(out), "--quiet"]) == 0
    s, run = Store(out), read(root / "data" / "run-00001.mcap")
    phys = run.channel("/physics")
    bodies = run.channel("/geometry").spec.extra_value("bodies")[1:]
    for b, body in enumerate(bodies):
        steps, xyz = s.series(f"/run-00001/world/real/{body}", "Transform3D:translation")
        np.testing.assert_array_equal(steps, np.arange(len(phys)))
        np.testing.assert_allclose(xyz[:, 0], phys.data["xpos"][:, b], rtol=0, atol=1e-6)
        _, quat = s.series(f"/run-00001/world/real/{body}", "Transform3D:quaternion")
        np.testing.assert_allclose(quat[:, 0], phys.data["xquat"][:, b][:, [1, 2, 3, 0]], atol=1e-6)
    geoms = run.channel("/geometry").spec.extra_value("geoms")
    cart = next(i for i, g in enumerate(geoms) if g["type"] == "box" and g["body"] != "world")
    half = s.static(f"/run-00001/world/real/{geoms[cart]['body']}/{cart}_{geoms[cart]['name']}", "Boxes3D:half_sizes")
    np.testing.assert_allclose(half[0], run.channel("/geometry").data["geom_size"][0, cart], rtol=1e-6)
    # ghosts: the newest forecast's median qpos through dm_control's own forward kinematics
    from dm_control import suite

    physics = suite.load("cartpole", "swingup").physics
    anchors = np.arange(5, 39, 4)
    lanes = W.lanes(6, 4)
    steps, ghost = s.series("/run-00001/world/imagined/pole_1", "Transform3D:translation")
    assert steps[0] == anchors[0]
    for t in (7, 20, 39):
        n = np.searchsorted(anchors, t, side="right") - 1
        qpos = [s.series(f"/run-00001/signals/physics/qpos/{i}/imagined/lane{n % lanes}") for i in range(2)]
        median = [v[list(st).index(t), 1] for st, v in qpos]  # lane n holds only anchor n's forecast at t
        physics.data.qpos[:] = median
        physics.forward()
        np.testing.assert_allclose(ghost[list(steps).index(t), 0], physics.named.data.xpos["pole_1"], atol=1e-5)
    assert "/run-00001/world/imagined/cart/3_cart" in s.chunks and not any(
        p.startswith("/run-00001/world/imagined/world") for p in s.chunks)
    assert ("3D", "/run-00001/world") in s.views


def test_mujoco_model_without_qpos_draws_real_bodies_only(cartpole, tmp_path, capsys):
    root, _ = cartpole
    ckpt = _train(root / "data", tmp_path / "obs_only")
    assert cli.main(["rollout", str(ckpt), str(root / "data"), "--runs", "run-00002", "--context", "6", "--every",
                     "4", "--horizon", "6", "--samples", "2", "--out", str(tmp_path / "o.rrd"), "--quiet"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not predict /physics qpos" in err[0] and "--obs /obs /physics" in err[0]
    s = Store(tmp_path / "o.rrd")
    assert "/run-00002/world/real/pole_1" in s.chunks and not any("/world/imagined" in p for p in s.chunks)


def test_bad_input_is_one_line(reactor, cartpole, tmp_path, capsys):
    data, ckpt = reactor["root"] / "data", reactor["ckpt"]
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00" * 64)
    for args, code, message in ((["rollout", junk, data, "--out", tmp_path / "x.rrd"], 1, "not a readable checkpoint"),
                                (["rollout", ckpt, data, "--out", tmp_path / "x.rrd", "--every", "30"], 2,
                                 "must not exceed the horizon")):
        res = worldmodel(*args)
        lines = res.stderr.strip().splitlines()
        assert res.returncode == code and len(lines) == 1 and message in lines[0], res.stderr
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "run-00000.mcap").write_bytes(b"not mcap")
    nan_run = simulate.simulate(simulate.ReactorCampaign(steps=70, sensors=SensorConfig(n_wavelengths=64)), 2, [0])[0]
    nan_run.action[30] = np.nan
    recording.write_run(simulate.ReactorCampaign(steps=70, sensors=SensorConfig(n_wavelengths=64)), nan_run,
                        tmp_path / "nan.mcap", 2, 1)
    (tmp_path / "exists.rrd").write_bytes(b"")
    cases = [
        (["rollout", ckpt, tmp_path / "nothing", "--out", tmp_path / "x.rrd"], 1, "no such file"),
        (["rollout", ckpt, tmp_path / "bad", "--out", tmp_path / "x.rrd"], 1, "not an MCAP"),
        (["rollout", ckpt, tmp_path / "nan.mcap", "--out", tmp_path / "x.rrd"], 1, "non-finite"),
        (["rollout", cartpole[1], data, "--out", tmp_path / "x.rrd"], 1, "no channel /obs"),
        (["rollout", ckpt, data, "--out", tmp_path / "x.txt"], 2, "must name an .rrd"),
        (["rollout", ckpt, data, "--out", tmp_path / "exists.rrd"], 1, "already exists"),
        (["rollout", ckpt, data, "--out", tmp_path / "x.rrd", "--runs", "9"], 2, "indices 0-3"),
        (["rollout", ckpt, data, "--out", tmp_path / "x.rrd", "--runs", "run-77"], 2, "no such run"),
        (["rollout", ckpt, data, "--out", tmp_path / "x.rrd", "--context", "500"], 1, "--context must be at most"),
        (["rollout", ckpt, data, "--out", tmp_path / "x.rrd", "--samples", "0"], 2, "positive integer"),
        (["rollout", ckpt, data, "--out", tmp_path / "x.rrd", "--threshold", "nan"], 2, "positive number"),
        (["whatif", ckpt, reactor["run"].path, "--at", "500", "--out", tmp_path / "x.rrd"], 2, "past the run's"),
        (["whatif", ckpt, reactor["run"].path, "--at", "5", "--actions", "bogus", "--out", tmp_path / "x.rrd"], 2,
         "bad action spec"),
    ]
    for args, code, message in cases:
        assert cli.main([str(a) for a in args]) == code, args
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], (args, lines)
    assert not (tmp_path / "x.rrd").exists() and (tmp_path / "exists.rrd").read_bytes() == b""


@pytest.mark.parametrize("kind, stochastic", [("transformer", "categorical"), ("rssm", "gaussian"),
                                              ("rssm", "none")])
def test_other_dynamics_filter_and_forecast(reactor, kind, stochastic):
    """Every anchor's state equals a separate filtering up to it (the transformer's holds its attention history);
    KL per variable sums to the KL."""
    ds = reactor["ds"]
    cfg = ModelConfig(kind=kind, stochastic=stochastic, deter=32, hidden=32, embed=32, stoch=4, classes=4,
                      encoder_units=32, decoder_units=32, transformer_context=16)
    model = T.build_model(RunConfig(cfg, DataConfig(), TrainConfig()), ds, "cpu").eval()
    obs, action = ds.val[0].obs[:40], ds.val[0].action[:40]
    rcfg = rollout.RolloutConfig(context=C, every=R, horizon=H, samples=K)
    anchors = rollout.anchors_of(len(obs), rcfg)
    filtered = rollout.filter_run(model, obs, action, anchors)
    whole = _observe(model, obs, action)
    np.testing.assert_allclose(filtered["kl"], whole["kl"][0].numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(filtered["kl_terms"].sum(1), filtered["kl"], rtol=1e-4, atol=1e-5)
    a = int(anchors[2])
    alone = _observe(model, obs[:a + 1], action[:a + 1])["state"]
    for key, value in alone.items():
        torch.testing.assert_close(filtered["states"][2][key], value, rtol=1e-4, atol=1e-5, msg=key)
    fc = rollout.forecast(model, filtered, action, anchors, rcfg)
    assert fc.quantiles.shape == (3, len(anchors), H + 1, obs.shape[1]) and np.isfinite(fc.quantiles).all()
    for q in fc.quantiles:  # step a of the forecast from a: the reconstruction
        np.testing.assert_allclose(q[:, 0], filtered["pred"][anchors])
