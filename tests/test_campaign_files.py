"""Output folders under concurrent writers, interrupted campaigns and their completion, and worker processes that
die with their parent: real `worldmodel` processes, real files."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import BIN, default_sigint, worldmodel
from plants.files import pid_alive, replacing
from plants.lock import FolderInUse, hold
from plants.reactor import campaign, simulate

CMD = [str(BIN / "worldmodel")] if (BIN / "worldmodel").exists() else [sys.executable, "-m", "worldmodel.cli"]
SMALL = ["--steps", "60", "--quiet"]


def _start(*args) -> subprocess.Popen:
    return subprocess.Popen(CMD + [str(a) for a in args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default_sigint)


def _wait_for(condition, timeout: float = 120.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def _runs(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.glob("run-*.mcap"))


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        if ppid == pid:
            out.append(int(stat.parent.name))
    return out


def _alive_after(pids: list[int], seconds: float) -> list[int]:
    """Those of ``pids`` still running ``seconds`` from now (or sooner, once none is)."""
    deadline = time.monotonic() + seconds
    while any(pid_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    return [p for p in pids if pid_alive(p)]


def _seed_of(path: Path) -> int:
    from plants.recording.own.peek import peek

    return peek(path).metadata["seed"]


# --- one writer per folder ---------------------------------------------------------------------------------------

def test_a_second_simulate_into_a_folder_in_use_is_refused_and_names_the_first(tmp_path):
    out = tmp_path / "c"
    first = _start("simulate", "cstr", "--runs", 1, "--steps", 1000, "--live", 0.01, "--seed", 1, "--out", out,
                   "--quiet")
    _wait_for(lambda: list(out.glob("run-00000.mcap.tmp-*")), what="the first writer")
    second = worldmodel("simulate", "cstr", "--runs", 2, "--seed", 2, "--out", out, *SMALL)
    still_running = first.poll() is None
    first.send_signal(signal.SIGINT)
    first.communicate(timeout=60)
    assert still_running, "the first simulate ended before the second was tried"
    assert second.returncode == 1, second.stderr
    lines = second.stderr.strip().splitlines()
    assert len(lines) == 1 and f"{out} is in use by worldmodel simulate (PID {first.pid}, since " in lines[0], lines
    assert "wait for it or choose another --out" in lines[0]
    assert _runs(out) == ["run-00000.mcap"] and _seed_of(out / "run-00000.mcap") == 1
    assert not (out / ".lock").exists()  # released with the holder


def test_shards_of_one_campaign_share_a_folder_others_are_refused(tmp_path):
    out = tmp_path / "d"
    first = _start("simulate", "cstr", "--runs", 4, "--steps", 1000, "--live", 0.01, "--seed", 1, "--shard", "0/2",
                   "--out", out, "--quiet")
    _wait_for(lambda: list(out.glob("run-00000.mcap.tmp-*")), what="shard 0/2")
    foreign = worldmodel("simulate", "cstr", "--runs", 4, "--seed", 2, "--shard", "1/2", "--out", out, *SMALL)
    shard = worldmodel("simulate", "cstr", "--runs", 4, "--steps", 1000, "--seed", 1, "--shard", "1/2", "--out", out,
                       "--quiet")
    whole = worldmodel("simulate", "cstr", "--runs", 4, "--seed", 1, "--out", out, "--overwrite", *SMALL)
    still_running = first.poll() is None
    first.send_signal(signal.SIGINT)
    first.communicate(timeout=60)
    assert still_running, "shard 0/2 ended before the others were tried"
    assert shard.returncode == 0, shard.stderr
    assert foreign.returncode == 1 and "shards of another campaign" in foreign.stderr, foreign.stderr
    assert f"in use by worldmodel simulate (PID {first.pid}, since" in foreign.stderr, foreign.stderr
    assert whole.returncode == 1 and f"in use by worldmodel simulate (PID {first.pid}" in whole.stderr, whole.stderr
    assert all(_seed_of(p) == 1 for p in out.glob("run-*.mcap"))
    assert {"run-00001.mcap", "run-00003.mcap"} <= set(_runs(out))


def test_a_second_train_into_a_folder_in_use_is_refused(tmp_path):
    data = tmp_path / "data"
    cfg = simulate.ReactorCampaign(steps=60)
    campaign.run_campaign(cfg, data, runs=4, seed=3)
    out = tmp_path / "run"
    tiny = ["--batch", 2, "--seq", 16, "--deter", 16, "--hidden", 16, "--stoch", 4, "--classes", 4, "--context", 4,
            "--validate-every", 1000, "--quiet"]
    first = _start("train", data, "--out", out, "--steps", 100000, *tiny)
    _wait_for(lambda: (out / "metrics.jsonl").exists() or first.poll() is not None, what="the first train")
    second = worldmodel("train", data, "--out", out, "--steps", 20, *tiny)
    still_running = first.poll() is None
    first.send_signal(signal.SIGINT)
    _, err = first.communicate(timeout=120)
    assert still_running, err
    assert second.returncode == 1, second.stderr
    lines = second.stderr.strip().splitlines()
    assert len(lines) == 1 and f"in use by worldmodel train (PID {first.pid}, since " in lines[0], lines
    steps = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    steps = [s for s in steps if s is not None]
    assert steps == sorted(steps) and len(steps) == len(set(steps))  # one writer's log, not two interleaved


def test_every_command_that_writes_refuses_an_out_another_process_holds(tmp_path):
    held, rrd = tmp_path / "held", tmp_path / "r.rrd"
    with hold(held, "the test's holder"), hold(rrd, "the test's holder", one_file=True):
        for args in (["train", tmp_path, "--out", held], ["evaluate", tmp_path, tmp_path, "--out", held],
                     ["monitor", tmp_path, tmp_path, "--out", held], ["rollout", tmp_path, tmp_path, "--out", rrd],
                     ["whatif", tmp_path, tmp_path / "x.mcap", "--at", 1, "--out", rrd]):
            res = worldmodel(*args)
            lines = res.stderr.strip().splitlines()
            assert res.returncode == 1 and len(lines) == 1, (args, res.stderr)
            assert f"is in use by the test's holder (PID {os.getpid()}, since" in lines[0], (args, lines[0])
    assert not list(tmp_path.rglob("*lock"))  # released, and the folder it made removed


def test_the_lock_dies_with_its_holder_and_excludes_this_process_too(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from plants.lock import hold\n"
                               f"with hold({str(tmp_path)!r}, 'a test holder'):\n"
                               "    print('held', flush=True); time.sleep(600)"],
                              stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(FolderInUse, match=rf"in use by a test holder \(PID {holder.pid}, since"):
        with hold(tmp_path):
            pass
    holder.kill()
    holder.wait()
    assert (tmp_path / ".lock").exists()  # what kill -9 leaves: the file, not the lock
    with hold(tmp_path, "this test"):
        with pytest.raises(FolderInUse, match="in use by this test"):
            with hold(tmp_path):
                pass
    assert list(tmp_path.iterdir()) == []


def test_a_run_file_is_never_renamed_over_one_that_appeared_meanwhile(tmp_path):
    path = tmp_path / "run-00000.mcap"
    with pytest.raises(FileExistsError, match="appeared while this command was writing it"):
        with replacing(path, clobber=False) as tmp:
            tmp.write_text("mine")
            path.write_text("another writer's")
    assert path.read_text() == "another writer's" and [p.name for p in tmp_path.iterdir()] == [path.name]
    cfg = simulate.ReactorCampaign(steps=20)
    run = simulate.simulate(cfg, 0, [0])[0]
    from plants.reactor.recording import write_run

    with pytest.raises(FileExistsError):
        write_run(cfg, run, path, 0, 1, overwrite=False)
    assert path.read_text() == "another writer's"


# --- completing an interrupted campaign --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted campaign, the one the interrupted ones are completed into."""
    out = tmp_path_factory.mktemp("reference")
    res = worldmodel("simulate", "cstr", "--runs", 24, "--steps", 300, "--seed", 7, "--fault", "random", "--workers",
                     2, "--out", out, "--quiet")
    assert res.returncode == 0, res.stderr
    return out


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT], ids=["kill-9", "ctrl-c"])
def test_an_interrupted_campaign_is_completed_by_resume(reference, tmp_path, sig):
    out = tmp_path / "cut"
    args = ["simulate", "cstr", "--runs", 24, "--steps", 300, "--seed", 7, "--fault", "random", "--out", out,
            "--quiet"]
    proc = _start(*args, "--workers", 2)
    _wait_for(lambda: _runs(out), what="a first run")
    proc.send_signal(sig)
    proc.communicate(timeout=60)
    assert proc.returncode == (-9 if sig == signal.SIGKILL else 130)
    time.sleep(1.0)
    done = _runs(out)
    assert 0 < len(done) < 24, "the campaign was not cut in the middle"
    again = worldmodel(*args)
    assert again.returncode == 1 and "--resume" in again.stderr
    info = worldmodel("info", out)
    assert f"incomplete campaign: {24 - len(done)} of its 24 runs missing" in info.stdout, info.stdout
    assert "--resume completes it" in info.stdout
    res = worldmodel(*args, "--resume", "--workers", 2)
    assert res.returncode == 0, res.stderr
    assert f"wrote {24 - len(done)} runs" in res.stdout and f"{len(done)} runs of the campaign were there" in res.stdout
    assert sorted(p.name for p in out.iterdir()) == _runs(reference)  # no temporaries, no lock file
    for name in _runs(reference):
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    assert "incomplete" not in worldmodel("info", out).stdout


def test_resume_replaces_a_live_run_cut_short_and_removes_only_dead_writers_temporaries(tmp_path):
    out, reference = tmp_path / "live", tmp_path / "reference"
    args = ["simulate", "cstr", "--runs", 2, "--steps", 600, "--seed", 7, "--fault", "random", "--quiet"]
    assert worldmodel(*args, "--out", reference).returncode == 0
    args += ["--out", out]
    proc = _start(*args, "--live", 0.005)
    _wait_for(lambda: list(out.glob("run-00000.mcap.tmp-*")), what="the live run")
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=60)
    assert proc.returncode == 130 and _runs(out) == ["run-00000.mcap"]  # finished with the samples it had
    assert (out / "run-00000.mcap").read_bytes() != (reference / "run-00000.mcap").read_bytes()
    dead = subprocess.Popen(["true"])
    dead.wait()
    (out / f"run-00001.mcap.tmp-{dead.pid}").write_bytes(b"left by a killed writer")
    live = out / f"run-00001.mcap.tmp-{os.getpid()}"
    live.write_bytes(b"a live writer's")
    assert not pid_alive(dead.pid) and pid_alive(os.getpid())
    res = worldmodel(*args, "--resume")
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in out.iterdir()) == ["run-00000.mcap", "run-00001.mcap", live.name]
    for name in _runs(out):
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name


def test_resume_refuses_a_folder_of_another_campaign(tmp_path):
    out = tmp_path / "other"
    assert worldmodel("simulate", "cstr", "--runs", 3, "--seed", 1, "--out", out, *SMALL).returncode == 0
    (out / "run-00001.mcap").unlink()
    cases = [(["--seed", 2], "seed 1 there, 2 in this one"), (["--wavelengths", 64], "config.sensors.n_wavelengths"),
             (["--steps", 61], "steps 60 there, 61 in this one"), (["--runs", 2], "campaign_runs 3 there, 2 in this one")]
    for flags, text in cases:
        res = worldmodel("simulate", "cstr", "--runs", 3, "--seed", 1, "--out", out, *SMALL, *flags, "--resume")
        lines = res.stderr.strip().splitlines()
        assert res.returncode == 1 and len(lines) == 1 and "another campaign" in lines[0], (flags, res.stderr)
        assert text in lines[0], (flags, lines[0])
    assert _runs(out) == ["run-00000.mcap", "run-00002.mcap"]
    from plants.reactor import campaign, simulate

    told = []
    cfg = simulate.ReactorCampaign(steps=60)
    campaign.run_campaign(cfg, tmp_path / "mine", 3, 1, progress=told.append)
    (tmp_path / "mine" / "run-00001.mcap").unlink()
    told.clear()
    campaign.run_campaign(cfg, tmp_path / "mine", 3, 1, progress=told.append, resume=True)
    assert told == [2, 1]  # the kept runs at once, then the one simulated
    both = worldmodel("simulate", "cstr", "--runs", 3, "--out", out, "--resume", "--overwrite", *SMALL)
    assert both.returncode == 2 and "choose one" in both.stderr


def test_resume_completes_a_gym_campaign(tmp_path):
    from plants.mujoco import plants as mp

    kw = dict(runs=4, steps=20, seed=3)
    mp.run_campaign("gym:Pendulum-v1", tmp_path / "ref", **kw)
    out = tmp_path / "cut"
    mp.run_campaign("gym:Pendulum-v1", out, shard=(0, 2), **kw)
    told = []  # a progress bar over the campaign's runs ends full: the 2 kept are counted too
    done = mp.run_campaign("gym:Pendulum-v1", out, resume=True, progress=told.append, **kw)
    assert [s["index"] for s in done] == [1, 3] and sum(told) == 4 and told[0] == 2
    for name in _runs(tmp_path / "ref"):
        assert (out / name).read_bytes() == (tmp_path / "ref" / name).read_bytes(), name
    with pytest.raises(FileExistsError, match="another campaign .policy"):
        mp.run_campaign("gym:Pendulum-v1", out, resume=True, policy="ou", **kw)


# --- the worker processes ----------------------------------------------------------------------------------------

def test_kill_9_of_simulate_takes_its_workers_with_it(tmp_path):
    out = tmp_path / "k"
    proc = subprocess.Popen(CMD + ["simulate", "cstr", "--runs", "300", "--steps", "600", "--workers", "2", "--out",
                                   str(out), "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_for(lambda: _runs(out), what="a first run")
    workers = _children(proc.pid)
    try:
        assert len(workers) >= 2, workers
        proc.kill()
        proc.wait(timeout=30)
        assert not _alive_after(workers, 5), "workers outlived their parent"
        written = _runs(out)
        time.sleep(2)
        assert _runs(out) == written and len(written) < 300
    finally:
        for p in workers:
            if pid_alive(p):
                os.kill(p, signal.SIGKILL)


def test_without_a_parent_death_signal_a_worker_still_ends_with_its_parent():
    """The portable fallback of plants.pool.die_with_parent: a thread that polls the parent's PID."""
    child = ("import os, sys, time; sys.platform = 'darwin'; from plants.pool import die_with_parent; "
             "die_with_parent(os.getppid()); print(os.getpid(), flush=True); time.sleep(60)")
    parent = subprocess.Popen([sys.executable, "-c", "import subprocess, sys, time; "
                               f"subprocess.Popen([sys.executable, '-c', {child!r}]); time.sleep(60)"],
                              stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    worker = int(parent.stdout.readline())
    try:
        assert pid_alive(worker)
        parent.kill()
        parent.wait(timeout=30)
        assert not _alive_after([worker], 3)
    finally:
        if pid_alive(worker):
            os.kill(worker, signal.SIGKILL)


@pytest.mark.parametrize("group", [False, True], ids=["parent-only", "process-group"])
def test_ctrl_c_stops_a_multi_worker_simulate_at_the_next_run(tmp_path, group):
    out = tmp_path / "i"
    proc = subprocess.Popen(CMD + ["simulate", "cstr", "--runs", "300", "--steps", "600", "--workers", "2", "--out",
                                   str(out), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=default_sigint)
    _wait_for(lambda: _runs(out), what="a first run")
    workers = _children(proc.pid)
    before, start = len(_runs(out)), time.monotonic()
    os.killpg(proc.pid, signal.SIGINT) if group else proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    took = time.monotonic() - start
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert took < 4.0, f"Ctrl-C took {took:.1f} s"
    assert len(_runs(out)) <= before + 2  # at most the run each worker was writing
    assert not _alive_after(workers, 2)
    assert sorted(p.name for p in out.iterdir()) == _runs(out)
