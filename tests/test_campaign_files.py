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
