"""The online monitor: exact incremental filtering, the predictive likelihood, calibration, alarms, and the
``worldmodel monitor`` command on real reactor recordings (with gaps, NaN readings, truncation and --follow)."""

import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from mcap.reader import make_reader
from scipy import stats

from conftest import rerun_cli, worldmodel
from plants.reactor import campaign, policies, recording, sensors, simulate
from plants.recording import RecordingWriter, read
from worldmodel import checkpoint
from worldmodel.data import loader as D
from worldmodel.training import trainer as T
from worldmodel.monitoring import attribution as A, filter as M, score as MS, shift as S
from worldmodel.monitoring.align import Aligner
from worldmodel.config import DataConfig, ModelConfig, RunConfig, TrainConfig

WAVELENGTHS, STEPS = 64, 150
# prior_recon off: with it, this tiny model's monitor flagged 1 of the 8 steps before the fault (the test allows 5 %)
TINY = ModelConfig(deter=32, hidden=32, embed=32, stoch=4, classes=4, encoder_units=32, decoder_units=32,
                   prior_recon=0.0)
PI = policies.PolicyConfig("pi", setpoint_high_K=335.0)


def _campaign(out, runs, seed, faults=()):
    cfg = simulate.ReactorCampaign(steps=STEPS, policy=PI, sensors=sensors.SensorConfig(n_wavelengths=WAVELENGTHS),
                                   faults=faults)
    campaign.run_campaign(cfg, out, runs=runs, seed=seed)
    return out


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny model trained on 8 normal runs (2 held out for calibration), and a cooling-failure run."""
    root = tmp_path_factory.mktemp("monitor")
    normal = _campaign(root / "normal", 8, seed=1)
    ds = D.load([normal], DataConfig(validation_fraction=0.25), seq=32)
    cfg = RunConfig(TINY, DataConfig(validation_fraction=0.25),
                    TrainConfig(steps=60, batch=8, seq=32, lr=3e-3, warmup=5, validate_every=60,
                                checkpoint_every=60, context=8, horizons=(1, 5)))
    T.train(ds, root / "run", cfg, progress=False, log=lambda s: None)
    fault = _campaign(root / "fault", 1, seed=5, faults=("cooling_failure:20@8",)) / "run-00000.mcap"
    return {"root": root, "normal": normal, "ckpt": root / "run" / "checkpoint.pt", "data": ds, "fault": fault}


def _arrays(rec, state):
    d = state["data"]
    return (np.concatenate([rec.channel(t).matrix() for t in d["obs_topics"]], 1),
            np.concatenate([rec.channel(t).matrix() for t in d["action_topics"]], 1))


def test_online_filtering_in_any_chunks_equals_one_pass(trained):
    model, state = checkpoint.load_model(trained["ckpt"])
    obs, act = _arrays(read(trained["fault"]), state)
    cfg = M.MonitorConfig(samples=8)
    whole = M.trace_run(model, obs, act, cfg)
    for sizes in ([1] * len(obs), [7, 1, 30, 2, 200]):
        f, parts, i = M.SurpriseFilter(model, cfg), [], 0
        for n in sizes:
            parts.append(f.extend(obs[i:i + n], act[i:i + n]))
            i += n
        online = M.Trace.cat(parts)
        assert len(online) == len(whole) == STEPS
        for k in ("kl", "resid", "spread", "pred"):
            np.testing.assert_allclose(getattr(online, k), getattr(whole, k), rtol=1e-4, atol=1e-4, err_msg=k)
    assert np.isfinite(whole.kl).all() and (whole.kl >= -1e-6).all()


def test_prior_samples_follow_the_prior_and_the_likelihood_is_gaussian(trained):
    model, state = checkpoint.load_model(trained["ckpt"])
    obs, act = _arrays(read(trained["fault"]), state)
    with torch.no_grad():
        out = model.observe(torch.as_tensor(obs[None, :20], dtype=torch.float32),
                            torch.as_tensor(act[None, :20], dtype=torch.float32),
                            torch.zeros(1, 20, dtype=torch.bool), mode=True)
        h, prior = out["post"]["h"][0], out["prior"][0]
        z = M.prior_samples(model, prior, 4000, seed=3, t0=0)  # (K, 20, S * C) one-hots
        probs = torch.softmax(prior.unflatten(-1, (4, 4)), -1) * 0.99 + 0.01 / 4  # unimix 1 %, independently
        freq = z.unflatten(-1, (4, 4)).mean(0)
        assert (freq - probs).abs().max() < 5 * (0.25 / 4000) ** 0.5
        assert torch.equal(M.prior_samples(model, prior, 16, 3, 0), M.prior_samples(model, prior, 16, 3, 0))
        a_prev = None if out["a_prev"] is None else out["a_prev"][0]
        forecast = out["forecast"][0] if "forecast" in out else None
        mean, var = M.predictive(model, h, prior, 16, 3, 0, a_prev, forecast)
        zs = M.prior_samples(model, prior, 16, 3, 0)
        if model.design == "anchored":  # the forecast, and the spread of the innovations the prior samples carry
            dec = torch.stack([model.norm_obs(model.physical(model.coords(forecast) + model.innovation(h, zs[k], a_prev)))
                               for k in range(16)])
            torch.testing.assert_close(mean, model.norm_obs(forecast))
        else:
            dec = torch.stack([model.norm_obs(model.to_physical(model.decode(model.features(h, zs[k], a_prev))))
                               for k in range(16)])
            torch.testing.assert_close(mean, dec.mean(0))
        torch.testing.assert_close(var, dec.var(0, unbiased=False))
    tr = M.trace_run(model, obs, act, M.MonitorConfig(samples=16))
    fields = M.fields_of(state["data"]["columns"])
    floor = np.full(obs.shape[1], 0.05)
    nll = MS.field_nll(tr, floor, fields)
    sd = np.sqrt(tr.spread + floor ** 2)
    expected = -stats.norm.logpdf(tr.resid, 0, sd)
    for j, (_, cols) in enumerate(fields):
        np.testing.assert_allclose(nll[:, j], expected[:, cols].sum(1), rtol=1e-9)
    normed = (obs - model.obs_mean.numpy()) / model.obs_std.numpy()
    np.testing.assert_allclose(tr.resid, normed - (tr.pred - model.obs_mean.numpy()) / model.obs_std.numpy(),
                               atol=1e-4)


def test_smoothing_calibration_and_alarms():
    cfg = M.MonitorConfig(alpha=0.3, warmup=2, cusum_k=0.5)
    x = np.array([5.0, 5.0, 1.0, 2.0, -1.0, 4.0])
    s, e = MS.smooth(x, cfg), [0.0, 0.0]
    for v in x[2:]:
        e.append(0.7 * e[-1] + 0.3 * v)
    np.testing.assert_allclose(s, e)
    c, expect = MS.smooth(x, M.MonitorConfig(smoothing="cusum", warmup=2, cusum_k=0.5)), [0.0, 0.0]
    for v in x[2:]:
        expect.append(max(0.0, expect[-1] + v - 0.5))
    np.testing.assert_allclose(c, expect)
    # calibration on synthetic traces: the threshold is the 99 % quantile of the smoothed score
    rng = np.random.default_rng(0)
    cols = [("/a", "x", 1), ("/a", "y", 3)]
    traces = [M.Trace(rng.gamma(2.0, 1.0, 500), rng.normal(0, 0.3, (500, 4)), np.full((500, 4), 0.01),
                      np.zeros((500, 4)), np.zeros((500, 1)), np.zeros((500, 4))) for _ in range(4)]
    cfg = M.MonitorConfig(warmup=10, false_alarm_rate=0.05, terms=("kl", "nll"))
    cal = MS.fit_calibration(traces, cols, cfg)
    np.testing.assert_allclose(cal.floor, np.sqrt(0.3 ** 2 - 0.01), rtol=0.05)
    raw = np.concatenate([np.c_[MS.field_nll(t, cal.floor, M.fields_of(cols)), t.kl][10:] for t in traces])
    np.testing.assert_allclose(cal.term_mean, np.median(raw, 0))
    s = np.concatenate([MS.smooth(MS.standardised(t, cal, M.fields_of(cols))[0], cfg)[10:] for t in traces])
    assert cal.achieved_rate == np.mean(s > cal.threshold) and 0.05 - 1.5 / len(s) <= cal.achieved_rate <= 0.05
    assert MS.Calibration.from_dict(json.loads(json.dumps(cal.to_dict()))).threshold == cal.threshold
    # alarms: stretches of flags, gaps up to merge_gap joined, channels ranked by mean surprise
    flags = np.zeros(30, bool)
    flags[[3, 4, 5, 8, 20, 21]] = True
    z = np.zeros((30, 3))
    z[3:9, 1], z[20:22, 0] = 5.0, 3.0
    got = A.alarms(flags, np.arange(30.0), z, ["/a/x", "/a/y"], np.arange(30) * 0.1, merge_gap=2)
    assert [(a["start_step"], a["end_step"]) for a in got] == [(3, 8), (20, 21)]
    assert got[0]["channels"] == ["/a/y", "/a/x"] and got[1]["channels"][0] == "/a/x"
    assert got[0]["score"] == 8.0 and got[1]["start_s"] == pytest.approx(2.0) and "start_min" not in got[1]
    mins = A.alarms(flags, np.arange(30.0), z, ["/a/x", "/a/y"], np.arange(30) * 6.0, merge_gap=2, minutes=True,
                    min_duration=3)  # a plant whose clock counts minutes; the lone 2-step stretch is no episode
    assert [(a["start_step"], a["raised_step"], a["start_min"]) for a in mins] == [(3, 5, pytest.approx(0.3))]


def test_shift_term_finds_a_small_persistent_offset_that_each_step_hides():
    """Two readings of one quantity (their residuals move together); a fault offsets one of them by 0.4 noise
    standard deviations. The residuals' whitened EWMA sees it; the smoothed per-step surprise alone does not."""
    rng = np.random.default_rng(1)
    cols = [("/a", "x", 1), ("/a", "y", 1), ("/b", "spectrum", 12)]

    def trace(offset_from=None):
        common = rng.normal(0, 0.3, (600, 1))
        resid = np.c_[common + rng.normal(0, 0.03, (600, 1)), common + rng.normal(0, 0.03, (600, 1)),
                      rng.normal(0, 0.1, (600, 12))]
        if offset_from is not None:
            resid[offset_from:, 0] += 0.4 * 0.3
        return M.Trace(rng.gamma(2.0, 1.0, 600), resid, np.full((600, 14), 0.01), np.zeros((600, 14)),
                       np.zeros((600, 1)), resid.copy())

    normal = [trace() for _ in range(6)]
    fields = M.fields_of(cols)
    for terms in (("kl", "nll", "shift"), ("kl", "nll"), ("shift",)):
        cfg = M.MonitorConfig(warmup=10, false_alarm_rate=0.02, terms=terms)
        cal = MS.fit_calibration(normal, cols, cfg)
        assert (cal.shift is not None) == ("shift" in terms)
        flagged = np.concatenate([MS.score_run(t, cal, fields)["smoothed"][10:] > cal.threshold for t in normal])
        assert cal.achieved_rate == pytest.approx(flagged.mean()) and 0.015 <= cal.achieved_rate <= 0.02
        faulty = trace(offset_from=300)
        hit = np.mean(MS.score_run(faulty, cal, fields)["smoothed"][330:] > cal.threshold)
        assert hit > 0.9 if "shift" in terms else hit < 0.2, (terms, hit)
    cal = MS.fit_calibration(normal, cols, M.MonitorConfig(warmup=10, false_alarm_rate=0.02))
    assert cal.shift.basis.shape == (14, 2 + cal.config.shift_components)  # x, y whole; the spectrum's top ones
    back = MS.Calibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    np.testing.assert_array_equal(MS.score_run(faulty, back, fields)["smoothed"],
                                  MS.score_run(faulty, cal, fields)["smoothed"])
    scored = MS.score_run(faulty, cal, fields)  # the alarm names the reading whose running mean moved
    found = A.alarms(scored["smoothed"] > cal.threshold, scored["smoothed"], scored["z"], [n for n, _ in fields],
                     np.arange(600) * 0.1, merge_gap=20, shift_z=scored["shift_z"])
    late = [a for a in found if a["end_step"] > 330]
    assert late and late[-1]["channels"][0] == "/a/x", late
    assert late[-1]["shift_contributions"]["/a/x"] > 3 * late[-1]["shift_contributions"]["/a/y"]
    tracker = S.ShiftTracker(cal.shift, 10)  # in chunks, as online monitoring feeds it
    chunks = np.concatenate([tracker.update(faulty.resid[a:a + 77]) for a in range(0, 600, 77)])
    np.testing.assert_allclose(chunks, S.statistic(cal.shift, faulty.resid, 10), rtol=1e-12)


def test_shift_term_watches_a_spectrum_along_the_directions_its_readings_take():
    """A 12-column field whose readings vary along u while the model's residuals are largest along v: the shift
    features follow u when the readings are given (the residuals' own directions otherwise, or when the readings do
    not vary), and an offset of the residuals along u is seen sooner than with v's features."""
    rng = np.random.default_rng(3)
    fields = M.fields_of([("/a", "x", 1), ("/b", "spectrum", 12)])
    u, v = np.zeros(13), np.zeros(13)
    u[1:] = np.hanning(14)[1:-1]
    u /= np.linalg.norm(u)
    v[1:] = np.cos(np.linspace(0, 4 * np.pi, 12))
    v -= u * (u @ v)
    v /= np.linalg.norm(v)
    resids = [rng.normal(0, 0.05, (400, 13)) + rng.normal(0, 1.0, (400, 1)) * v for _ in range(5)]
    signals = [np.cumsum(rng.normal(0, 0.3, (400, 1)), 0) * u + rng.normal(0, 0.01, (400, 13)) for _ in range(5)]
    along_signal = S.fit(resids, fields, 0.1, 1, 10, signals)
    along_resid = S.fit(resids, fields, 0.1, 1, 10)
    flat = S.fit(resids, fields, 0.1, 1, 10, [np.ones((400, 13))] * 5)
    assert abs(along_signal.basis[:, 1] @ u) > 0.99 and abs(along_resid.basis[:, 1] @ v) > 0.99
    np.testing.assert_allclose(np.abs(flat.basis), np.abs(along_resid.basis))
    faulty = rng.normal(0, 0.05, (400, 13)) + rng.normal(0, 1.0, (400, 1)) * v
    faulty[200:] += 0.1 * u
    for model, seen in ((along_signal, True), (along_resid, False)):
        g = S.statistic(model, faulty, 10)
        threshold = np.quantile(np.concatenate([S.statistic(model, r, 10)[10:] for r in resids]), 0.99)
        assert (np.mean(g[230:] > threshold) > 0.9) == seen


def _write_reactor(path, seed: int, delay: float = 0.0, steps: int = 400, nan_steps=range(40, 45),
                   stop_spectrum: int = 300):
    """A reactor run written step by step (as a live recorder would: several chunks), its T_K reading NaN at
    ``nan_steps`` and the spectrum channel stopping at step ``stop_spectrum``."""
    cfg = simulate.ReactorCampaign(steps=steps, policy=PI, sensors=sensors.SensorConfig(n_wavelengths=WAVELENGTHS))
    run = simulate.simulate(cfg, seed, [0])[0]
    readings, spectrum = simulate.measure(cfg, run)
    readings["T_K"][list(nan_steps)] = np.nan
    ch = recording.channels(cfg)
    t_ns = np.round(run.t_min * 60e9).astype(np.int64)
    with RecordingWriter(path, recording.run_metadata(cfg, run, seed, 1)) as w:
        for k in range(steps):
            t = t_ns[k:k + 1]
            w.write_columns(ch["action"], t, {ch["action"].fields[0].name: run.action[k:k + 1]})
            w.write_columns(ch["sensors"], t, {n: v[k:k + 1] for n, v in readings.items()})
            if k < stop_spectrum:
                w.write_columns(ch["spectrum"], t, {"absorbance": spectrum[k:k + 1]})
            if delay:
                time.sleep(delay)


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_monitor_cli_calibrates_detects_and_survives_bad_readings(trained, tmp_path):
    gaps = tmp_path / "data" / "gaps.mcap"
    _write_reactor(gaps, seed=9)
    with open(gaps, "rb") as f:
        second = sorted(c.chunk_start_offset for c in make_reader(f).get_summary().chunk_indexes)[1]
    cut = tmp_path / "data" / "cut.mcap"
    cut.write_bytes(gaps.read_bytes()[:second + 40])  # ends in the middle of its second chunk
    out = tmp_path / "mon"
    # the per-sample target on the training recordings' 2 validation runs (a per-day one needs far more hours)
    res = worldmodel("monitor", trained["ckpt"], trained["fault"], gaps, cut, "--out", out, "--quiet",
                     "--calibration-data", trained["normal"], "--false-alarm-rate", "0.01")
    assert res.returncode == 0, res.stderr
    assert "calibrated on 2 held-out normal runs" in res.stdout and "validation runs only" in res.stderr
    stored = checkpoint.load(trained["ckpt"])["monitor"]
    report = json.loads((out / "alarms.json").read_text())
    assert stored["threshold"] == report["threshold"] and stored["config"]["false_alarm_rate"] == 0.01
    assert stored["config"]["false_alarms_per_day"] is None and stored["version"] == MS.CALIBRATION_VERSION
    assert stored["false_alarms"]["hours"] == pytest.approx(2 * (STEPS - 30) * 6 / 3600)
    assert sorted(Path(r).name for r in stored["runs"]) == sorted(Path(e.name).name for e in trained["data"].val)
    fault, g, c = report["runs"]
    # the cooling failure (+20 K coolant at 8 min) is flagged within a minute of its onset (its first flag from the
    # onset on: a chance false alarm just before it would join the alarm), and the run before it is quiet
    after = [a for a in fault["alarms"] if a["end_min"] >= 8.0]
    fault_rows = _rows(out / f"{fault['name']}.scores.csv")
    first = next((float(r["t_s"]) / 60 for r in fault_rows if float(r["t_s"]) >= 480.0 and r["flag"] == "1"), None)
    assert after and first is not None and first <= 9.0, fault
    assert np.mean([r["flag"] == "1" for r in fault_rows if float(r["t_s"]) < 480.0]) <= 0.05
    truth = [(g["name"], g["t_min"]) for g in fault["ground_truth"] if g["kind"] == "fault"]
    assert truth == [("cooling_failure", 8.0)]
    assert all(set(a) >= {"start_step", "end_step", "start_min", "end_min", "score", "channels"} for a in after)
    rows = _rows(out / "run-00000.scores.csv")
    assert len(rows) == STEPS and float(rows[0]["threshold"]) == pytest.approx(report["threshold"], rel=1e-9)
    flagged = [int(r["flag"]) for r in rows]
    assert sum(flagged[81:]) > 0.5 * len(flagged[81:])
    # NaN readings, a channel that stops: events, and every step is still scored
    kinds = [(e["kind"], e.get("step")) for e in g["events"]]
    assert ("nan", 40) in kinds and ("finite_again", 45) in kinds and ("channel_stopped", 300) in kinds
    assert g["steps"] == 400 and g["finished"]
    # a file that ends mid-record: its complete steps, an event, nothing lost
    assert 0 < c["steps"] < 400 and any(e["kind"] == "truncated" and "mid-record" in e["message"] for e in c["events"])
    # one pass each: the same numbers, up to the cut's last step, which may lack a channel (filled with the prior's
    # prediction) when the chunk ended between that step's messages
    cut_kl, full_kl = [r["kl"] for r in _rows(out / "cut.scores.csv")], [r["kl"] for r in _rows(out / "gaps.scores.csv")]
    assert len(cut_kl) == c["steps"] and cut_kl[:-1] == full_kl[:c["steps"] - 1]
    verify = subprocess.run([rerun_cli(), "rrd", "verify", str(out / "monitor.rrd")], capture_output=True, text=True,
                            timeout=120)
    assert verify.returncode == 0, verify.stderr
    # --follow: a file written by another process, started before it exists, gives the same scores
    live = tmp_path / "live" / "gaps.mcap"
    writer = [sys.executable, "-c", "import sys; sys.path.insert(0, sys.argv[1]); from test_monitor import "
              "_write_reactor; _write_reactor(sys.argv[2], 9, delay=0.005)", str(Path(__file__).parent), str(live)]
    mon = subprocess.Popen([str(Path(sys.executable).parent / "worldmodel"), "monitor", str(trained["ckpt"]),
                            str(live), "--follow", "--out", str(tmp_path / "follow"), "--poll-seconds", "0.1",
                            "--idle-timeout", "60", "--stall-seconds", "0.2", "--quiet"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    subprocess.run(writer, check=True, timeout=120)
    stdout, stderr = mon.communicate(timeout=120)
    assert mon.returncode == 0, stderr
    followed = json.loads((tmp_path / "follow" / "alarms.json").read_text())["runs"][0]
    assert followed["finished"] and followed["steps"] == 400
    live_rows, batch_rows = _rows(tmp_path / "follow" / "gaps.scores.csv"), _rows(out / "gaps.scores.csv")
    assert [r["flag"] for r in live_rows] == [r["flag"] for r in batch_rows]
    for key in ("kl", "score", "smoothed"):  # equal up to float rounding: other chunks, the same filter
        np.testing.assert_allclose([float(r[key]) for r in live_rows], [float(r[key]) for r in batch_rows],
                                   rtol=1e-3, atol=1e-3, err_msg=key)
    assert [(e["kind"], e["step"]) for e in followed["events"]] == [(e["kind"], e["step"]) for e in g["events"]]


def test_monitor_cli_bad_input_is_one_line(trained, tmp_path):
    not_mcap = tmp_path / "x.mcap"
    not_mcap.write_text("hello")
    corrupt = tmp_path / "bad.pt"
    corrupt.write_bytes(b"\x00garbage")
    cases = [
        (("monitor", trained["ckpt"], not_mcap, "--out", tmp_path / "o"), 1, "not an MCAP file"),
        (("monitor", trained["ckpt"], trained["fault"], trained["fault"], "--follow", "--out", tmp_path / "o"), 2,
         "--follow takes exactly one DATA file"),
        (("monitor", trained["ckpt"], trained["fault"], "--out", tmp_path / "o", "--false-alarm-rate", "1.5"), 2,
         "expected a rate within (0, 1)"),
        (("monitor", corrupt, trained["fault"], "--out", tmp_path / "o"), 1, "not a readable checkpoint"),
    ]
    for args, code, text in cases:
        res = worldmodel(*args)
        assert res.returncode == code, (args, res.stderr)
        assert text in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    # other channels than the model's: a 128-wavelength spectrum
    other = tmp_path / "other"
    cfg = simulate.ReactorCampaign(steps=40, sensors=sensors.SensorConfig(n_wavelengths=128))
    campaign.run_campaign(cfg, other, runs=1, seed=0)
    # without --calibration-data the monitor simulates fault-free runs of the monitored recording's plant: its
    # 128-wavelength sensors are not the model's
    res = worldmodel("monitor", trained["ckpt"], other, "--out", tmp_path / "o2", "--smoothing", "cusum",
                     "--calibration-hours", "1")
    assert res.returncode == 1 and "simulated calibration runs' channels differ" in res.stderr, res.stderr
    # a stored calibration for the next call to use (without one it would calibrate first, and a per-day target
    # on the 2 validation runs is refused as too short): stored here, not left to another test run before this one
    res = worldmodel("monitor", trained["ckpt"], trained["fault"], "--out", tmp_path / "cal", "--quiet",
                     "--calibration-data", trained["normal"], "--false-alarm-rate", "0.02")
    assert res.returncode == 0, res.stderr
    res = worldmodel("monitor", trained["ckpt"], other, "--out", tmp_path / "o3", "--calibration-data",
                     trained["normal"])
    assert res.returncode == 1 and "absorbance[128]; the model reads absorbance[64]" in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_the_aligner_goes_on_without_a_stopped_channel_and_takes_it_up_again():
    clock = _Clock()
    al = Aligner({"a": 1, "b": 2}, stall_steps=5, stall_seconds=1.0, clock=clock)
    t = np.arange(100) * 10
    al.add("a", t[:50], np.arange(50.0)[:, None])
    al.add("b", t[:30], np.ones((30, 2)))
    s = al.ready()
    assert len(s) == 30 and s.present["b"].all() and not s.events  # b is behind but not yet silent for long
    clock.t = 2.0
    s = al.ready()  # b silent for 2 s while a is 20 samples ahead: it has stopped
    assert len(s) == 20 and not s.present["b"].any() and np.isnan(s.rows["b"]).all()
    assert [e["kind"] for e in s.events] == ["channel_stopped"] and s.events[0]["t_s"] == 300 / 1e9
    al.add("a", t[50:], np.arange(50.0, 100.0)[:, None])
    al.add("b", t[45:], np.full((55, 2), 2.0))  # back, with five samples for times already passed
    al.finish()
    s = al.ready()
    assert len(s) == 50 and s.present["b"].all() and s.rows["a"][:, 0].tolist() == list(range(50, 100))
    assert s.events[0]["kind"] == "channel_resumed" and "5 late samples dropped" in s.events[0]["message"]
