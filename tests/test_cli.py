"""The worldmodel command as a user runs it: simulate, info, demo, and bad input."""

import json
import subprocess

import numpy as np
import pytest

from conftest import default_sigint, rerun_cli, worldmodel
from plants.recording import read


def _arrays(path):
    rec = read(path)
    return {(t, f): v for t, c in rec.channels.items() for f, v in c.data.items()}


@pytest.fixture(scope="module")
def one_worker(tmp_path_factory):
    out = tmp_path_factory.mktemp("w1")
    res = worldmodel("simulate", "cstr", "--runs", 6, "--steps", 80, "--seed", 5, "--fault", "random",
                     "--out", out, "--quiet")
    assert res.returncode == 0, res.stderr
    return out, res


def test_simulate_writes_one_file_per_run(one_worker):
    out, res = one_worker
    assert sorted(p.name for p in out.iterdir()) == [f"run-{i:05d}.mcap" for i in range(6)]
    assert "wrote 6 runs x 80 steps" in res.stdout


def test_simulate_live_writes_the_same_runs_sample_by_sample(one_worker, tmp_path):
    out, _ = one_worker
    res = worldmodel("simulate", "cstr", "--runs", 2, "--steps", 80, "--seed", 5, "--fault", "random",
                     "--out", tmp_path / "live", "--live", 0, "--quiet")
    assert res.returncode == 0, res.stderr
    for i in range(2):
        name = f"run-{i:05d}.mcap"
        a, b = _arrays(out / name), _arrays(tmp_path / "live" / name)
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    bad = worldmodel("simulate", "cstr", "--runs", 2, "--live", 0, "--workers", 2, "--out", tmp_path / "x")
    assert bad.returncode == 2 and "--live" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "x").exists()
    neg = worldmodel("simulate", "cstr", "--live", -1, "--out", tmp_path / "y")
    assert neg.returncode == 2 and "Traceback" not in neg.stderr


def test_ctrl_c_during_a_live_recording_keeps_what_it_recorded(tmp_path):
    import signal
    import sys
    import time

    from conftest import BIN

    exe = BIN / "worldmodel"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "worldmodel.cli"]
    out = tmp_path / "live"
    proc = subprocess.Popen(cmd + ["simulate", "cstr", "--runs", "1", "--steps", "600", "--live", "0.01", "--out",
                                   str(out), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default_sigint)
    deadline = time.monotonic() + 60
    while not list(out.glob("run-00000.mcap.tmp-*")) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)  # about 100 samples in
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    rec = read(out / "run-00000.mcap")  # finished, under its final name
    assert 10 < len(rec.channel("/cstr/sensors")) < 600 and not rec.truncated
    assert not list(out.glob("*.tmp-*"))


def test_same_seed_same_arrays_whatever_the_worker_count_or_shard(one_worker, tmp_path):
    out, _ = one_worker
    res = worldmodel("simulate", "cstr", "--runs", 6, "--steps", 80, "--seed", 5, "--fault", "random",
                     "--out", tmp_path / "w2", "--workers", 2, "--quiet")
    assert res.returncode == 0, res.stderr
    for shard in ("0/2", "1/2"):
        res = worldmodel("simulate", "cstr", "--runs", 6, "--steps", 80, "--seed", 5, "--fault", "random",
                         "--out", tmp_path / "sharded", "--shard", shard, "--quiet")
        assert res.returncode == 0, res.stderr
    for i in range(6):
        name = f"run-{i:05d}.mcap"
        a = _arrays(out / name)
        for other in (tmp_path / "w2" / name, tmp_path / "sharded" / name):
            b = _arrays(other)
            assert a.keys() == b.keys()
            for k in a:
                np.testing.assert_array_equal(a[k], b[k], err_msg=f"{other} {k}")


def test_different_seed_different_runs(one_worker, tmp_path):
    out, _ = one_worker
    res = worldmodel("simulate", "cstr", "--runs", 1, "--steps", 80, "--seed", 6, "--out", tmp_path, "--quiet")
    assert res.returncode == 0
    a, b = _arrays(out / "run-00000.mcap"), _arrays(tmp_path / "run-00000.mcap")
    assert not np.array_equal(a[("/cstr/sensors", "T_K")], b[("/cstr/sensors", "T_K")])


def test_info_on_a_file_and_a_folder(one_worker):
    out, _ = one_worker
    res = worldmodel("info", out / "run-00000.mcap")
    assert res.returncode == 0, res.stderr
    for text in ("/cstr/sensors", "/cstr/spectrum", "80 msgs", "absorbance[128] AU", "seed 5", "faults"):
        assert text in res.stdout
    res = worldmodel("info", out)
    assert res.returncode == 0 and "6 recordings" in res.stdout and "policies:" in res.stdout
    data = json.loads(worldmodel("info", out / "run-00001.mcap", "--json").stdout)
    assert data["steps"] == 80 and data["run_index"] == 1
    assert {c["topic"]: c["messages"] for c in data["channels"]}["/cstr/state"] == 80


def test_existing_output_is_kept(one_worker):
    out, _ = one_worker
    before = (out / "run-00000.mcap").read_bytes()
    res = worldmodel("simulate", "cstr", "--runs", 2, "--steps", 10, "--seed", 1, "--out", out, "--quiet")
    assert res.returncode == 1
    assert "already exists" in res.stderr and "--overwrite" in res.stderr
    assert (out / "run-00000.mcap").read_bytes() == before


@pytest.mark.parametrize("args, message", [
    (["simulate", "cstr", "--runs", "0"], "--runs"),
    (["simulate", "cstr", "--steps", "-5"], "--steps"),
    (["simulate", "cstr", "--seed", "x"], "--seed"),
    (["simulate", "cstr", "--shard", "3/2"], "--shard"),
    (["simulate", "cstr", "--fault", "meltdown"], "unknown fault"),
    (["simulate", "cstr", "--fault", "fouling:abc"], "MAGNITUDE"),
    (["simulate", "cstr", "--wavelengths", "12"], "64-256"),
    (["simulate", "reactor9"], "unknown plant"),
    (["simulate", "cstr", "--policy", "ou"], "not a reactor policy"),
    (["simulate", "dmc:cartpole-swingup", "--fault", "random"], "only apply to the reactor"),
    (["simulate", "cstr", "--sample-period-min", "nan"], "positive"),
    (["frobnicate"], "invalid choice"),
    ([], "a command is needed"),
])
def test_bad_usage_is_one_line_and_exit_2(args, message, tmp_path):
    res = worldmodel(*args, "--out", tmp_path) if args[:1] == ["simulate"] else worldmodel(*args)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], res.stderr
    assert "Traceback" not in res.stderr


def test_bad_files_are_one_line_and_nonzero(one_worker, tmp_path):
    out, _ = one_worker
    (tmp_path / "junk.mcap").write_bytes(b"\x00" * 100)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes((out / "run-00000.mcap").read_bytes()[:200])
    for path, message in ((tmp_path / "absent.mcap", "no such file"), (tmp_path / "junk.mcap", "not an MCAP"),
                          (cut, "damaged")):
        res = worldmodel("info", path)
        assert res.returncode == 1, res.stdout
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0] and "Traceback" not in res.stderr


def test_truncated_file_shows_what_was_recovered_and_exits_1(tmp_path):
    res = worldmodel("simulate", "cstr", "--runs", 1, "--steps", 600, "--out", tmp_path, "--quiet")
    assert res.returncode == 0
    data = (tmp_path / "run-00000.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 3 // 4])
    res = worldmodel("info", cut)
    assert res.returncode == 1
    assert "TRUNCATED" in res.stdout and "/cstr/spectrum" in res.stdout
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "truncated" in lines[0] and "recovered" in lines[0]


def test_ctrl_c_keeps_complete_recordings_only(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    exe = Path(sys.executable).parent / "worldmodel"
    proc = subprocess.Popen([str(exe), "simulate", "cstr", "--runs", "300", "--workers", "2", "--out", str(tmp_path),
                             "--quiet"], start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=default_sigint)
    deadline = time.time() + 120
    while not list(tmp_path.glob("run-*.mcap")) and time.time() < deadline:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does: the whole process group
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    files = sorted(tmp_path.iterdir())
    assert files and all(f.name.endswith(".mcap") for f in files), [f.name for f in files]
    assert len(files) < 300
    for f in files:
        assert not read(f).truncated


def test_demo_runs_small(tmp_path):
    rrd = tmp_path / "demo.rrd"
    res = worldmodel("demo", "--runs", 10, "--steps", 80, "--workers", 1, "--train-steps", 4, "--out",
                     tmp_path / "demo", "--model-out", tmp_path / "model", "--rrd", rrd, "--quiet")
    assert res.returncode == 0, res.stderr
    assert len(list((tmp_path / "demo").glob("run-*.mcap"))) == 10
    assert "10 recordings" in res.stdout and f"rerun {rrd}" in res.stdout
    assert "open-loop normalised MSE, mean of the readings, h1" in res.stdout
    assert (tmp_path / "model" / "checkpoint.pt").exists()
    # the evaluation's per-reading table, and the line saying reading by reading whether the model beats ARX
    for reading in ("T_K", "Tj_K", "P_kPa", "coolant_inlet_K", "absorbance", "mean of readings"):
        assert f"\n{reading} " in res.stdout, reading
    assert "model beats arx(2,2) at every horizon 1..50: T_K " in res.stdout
    report = json.loads((tmp_path / "model" / "evaluation" / "metrics.json").read_text())
    assert sorted(m["kind"] for m in report["models"].values()) == ["arx", "persistence", "world_model"]
    assert "[6/6] monitoring" in res.stdout
    assert (tmp_path / "model" / "monitor" / "alarms.json").exists() or "skipped monitoring" in res.stdout
    verify = subprocess.run([rerun_cli(), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr


def test_progress_bars_are_on_stderr_late_and_none_when_quiet(capsys):
    from worldmodel import progress

    def run(**options) -> str:
        bar = progress.bar(total=3, desc="work", unit="run", **options)
        bar.update(3)
        bar.close()
        out, err = capsys.readouterr()
        assert out == ""
        return err

    # stderr captured here is no terminal: a plain line, not a bar (tests/test_progress.py has the terminal)
    assert "work: 3/3 run [" in run(delay=0) and "run/s" in run(delay=0) and "\r" not in run(delay=0)
    assert run() == ""  # done before the delay: no bar at all
    assert run(quiet=True, delay=0) == ""
    assert list(progress.bar(range(7), desc="items", quiet=True)) == list(range(7))  # a bar over an iterable


def test_help_for_every_command(capsys):
    from worldmodel.cli import COMMANDS, build_parser

    assert {"simulate", "info", "train", "evaluate", "rollout", "whatif", "monitor", "demo", "bench",
            "explore"} <= set(COMMANDS)
    for cmd in COMMANDS:
        with pytest.raises(SystemExit) as exit_:
            build_parser().parse_args([cmd, "--help"])
        assert exit_.value.code == 0
        assert "usage: worldmodel " + cmd in capsys.readouterr().out
    res = worldmodel("demo", "--help")  # and through the console script
    assert res.returncode == 0 and "usage: worldmodel demo" in res.stdout


def test_simulate_dm_control_and_gym_episodes(tmp_path):
    for plant in ("dmc:cartpole-swingup", "gym:Pendulum-v1"):
        out = tmp_path / plant.replace(":", "-")
        res = worldmodel("simulate", plant, "--runs", 2, "--steps", 20, "--policy", "ou", "--out", out, "--quiet")
        assert res.returncode == 0, res.stderr
        assert "wrote 2 episodes" in res.stdout
        res = worldmodel("info", out / "run-00001.mcap")
        assert res.returncode == 0, res.stderr
        assert "/obs" in res.stdout and "/action" in res.stdout and plant in res.stdout


@pytest.mark.parametrize("args, message", [
    (["simulate", "dmc:cartpole-fly"], "cartpole-swingup"),
    (["simulate", "gym:NoSuchEnv-v0"], "Pendulum-v1"),
    (["simulate", "gym:CartPole-v1", "--policy", "ou"], "ou"),
    (["simulate", "dmc:cartpole-swingup", "--policy", "prbs"], "not an exploration policy"),
])
def test_bad_mujoco_usage_is_one_line_and_exit_2(args, message, tmp_path):
    res = worldmodel(*args, "--out", tmp_path, "--steps", 5, "--runs", 1)
    assert res.returncode == 2, (res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], res.stderr
