import os

# Two pytest-xdist workers on two cores: one thread each, or OpenMP threads spin against each other
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path, monkeypatch):
    """Each test gets its own decoded-array cache folder."""
    monkeypatch.setenv("WORLDMODEL_CACHE", str(tmp_path / "cache"))


def default_sigint() -> None:
    """``preexec_fn`` of a child process that a test interrupts: SIGINT back to its default action. A shell's
    background job (``cmd &``, nohup) starts with SIGINT ignored and passes that down to every child, where
    Python then leaves it ignored and Ctrl-C does nothing."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def rerun_cli() -> str:
    exe = BIN / "rerun"
    if exe.exists():
        return str(exe)
    found = shutil.which("rerun")
    if not found:
        pytest.fail("the rerun CLI (from rerun-sdk) is not installed")
    return found


def worldmodel(*args, cwd=None, env=None, timeout=300):
    """Run the installed console script; returns CompletedProcess with text output."""
    exe = BIN / "worldmodel"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "worldmodel.cli"]
    full_env = {**os.environ, **(env or {})}
    return subprocess.run(cmd + [str(a) for a in args], cwd=cwd, env=full_env, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="session")
def tiny_reactor(tmp_path_factory):
    """Three 120-step reactor runs (64 wavelengths), simulated once per session by the CLI: data for tests of
    what training writes."""
    out = tmp_path_factory.mktemp("tiny-reactor") / "data"
    res = worldmodel("simulate", "cstr", "--runs", "3", "--steps", "120", "--wavelengths", "64", "--out", out,
                     "--quiet")
    assert res.returncode == 0, res.stderr
    return out
