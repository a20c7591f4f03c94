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
    from plants.recording.peek import peek

    return peek(path).metadata["seed"]


# --- one writer per folder ---------------------------------------------------------------------------------------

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
