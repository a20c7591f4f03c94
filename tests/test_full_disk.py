"""Writers on a full file system: every command fails within seconds with one line naming the file, exit 1, and
leaves what was complete (earlier files intact, no half file under a final name, no temporary left).

The full file system is real: a small tmpfs mounted in a user namespace (``unshare -rm``), skipped where that is
not permitted. The same failures without privileges: a file-size limit (RLIMIT_FSIZE; Python ignores SIGXFSZ, so
a write past it fails with EFBIG, as one past a full disk fails with ENOSPC).
"""

import json
import os
import resource
import shutil
import subprocess
import sys
import time

import pytest

from conftest import default_sigint
from plants.reactor import campaign, simulate, sensors
from worldmodel import checkpoint

TINY = ["--batch", "2", "--seq", "16", "--deter", "16", "--hidden", "16", "--stoch", "4", "--classes", "4",
        "--context", "4", "--quiet"]
HANG = 60
"""Seconds after which a command counts as hanging (it is killed: exit 124)."""


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "worldmodel.cli", *[str(a) for a in args]]


def _env(tmp_path) -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path), "WORLDMODEL_CACHE": str(tmp_path / "cache")}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """Six short reactor runs, a tiny model trained on them with its monitor calibration stored."""
    root = tmp_path_factory.mktemp("full")
    campaign.run_campaign(simulate.ReactorCampaign(steps=100, sensors=sensors.SensorConfig(n_wavelengths=64)),
                          root / "data", runs=6, seed=3)
    env = _env(root)
    for cmd in (_cli("train", root / "data", "--out", root / "model", "--steps", 4, *TINY),
                _cli("monitor", root / "model", root / "data" / "run-00000.mcap", "--out", root / "calibrated",
                     "--calibration-data", root / "data", "--false-alarm-rate", "0.01", "--quiet")):
        res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
        assert res.returncode == 0, res.stderr
    return root


def _can_mount(tmp_path) -> str | None:
    """Why a user namespace with a tmpfs cannot be had here (None: it can)."""
    if shutil.which("unshare") is None:
        return "no unshare command"
    (tmp_path / "probe").mkdir()
    res = subprocess.run(["unshare", "-rm", "sh", "-c", f"mount -t tmpfs -o size=64k tmpfs {tmp_path / 'probe'}"],
                         capture_output=True, text=True, timeout=30)
    if res.returncode:
        return f"a user namespace with a tmpfs mount (unshare -rm) is not permitted here: {res.stderr.strip()}"
    return None


@pytest.fixture
def full_fs(tmp_path):
    """run(size, command, before=None) -> (exit status, stderr, {name: bytes} of what the full file system held
    after it): ``command`` runs with DIR (a fresh tmpfs of ``size`` bytes, mounted at tmp_path/"fs" in a user
    namespace) and ``before`` (a folder) copied into it first; killed after HANG s."""
    why = _can_mount(tmp_path)
    if why:
        pytest.skip(why)
    if resource.getpagesize() != 4096:
        pytest.skip("the file system sizes here are for 4 KiB pages (a tmpfs rounds its size up to whole pages)")
    mnt, after = tmp_path / "fs", tmp_path / "after"
    mnt.mkdir()

    def run(size: int, command: list, before=None):
        after.mkdir(exist_ok=False)
        script = (f'mount -t tmpfs -o size={size} tmpfs "{mnt}" || exit 99\n'
                  + (f'cp -a "{before}/." "{mnt}/"\n' if before else "")
                  + f'timeout {HANG} "$@"; code=$?\ncp -a "{mnt}/." "{after}/"\nexit $code\n')
        res = subprocess.run(["unshare", "-rm", "sh", "-c", script, "sh", *[str(c) for c in command]],
                             capture_output=True, text=True, env=_env(tmp_path), timeout=HANG + 60,
                             preexec_fn=default_sigint)
        files = {str(p.relative_to(after)): p.read_bytes() for p in sorted(after.rglob("*")) if p.is_file()}
        shutil.rmtree(after)
        return res.returncode, res.stderr, files

    run.mnt = mnt
    return run


def _failed_with_one_line(code: int, err: str, message: str) -> None:
    """Exit 1 (not killed as hanging) with one line on stderr: 'worldmodel: error: ' + message + anything."""
    assert code != 124, f"it hung: killed after {HANG} s"
    assert code == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"worldmodel: error: {message}"), err
    assert "Traceback" not in err


def _whole(files: dict) -> None:
    """No temporary file left, and every file there complete: JSON parses, logs end with whole lines."""
    assert not [n for n in files if ".tmp-" in n], list(files)
    for name, data in files.items():
        if name.endswith(".json"):
            json.loads(data)
        if name.endswith((".csv", ".jsonl")):
            assert data.endswith(b"\n"), name
            lines = data.decode().splitlines()
            if name.endswith(".jsonl"):
                [json.loads(x) for x in lines]
            else:
                assert {len(x.split(",")) for x in lines} == {7}, name


@pytest.mark.parametrize("size", [8 << 10, 48 << 10])
def test_monitor_on_a_full_disk_fails_at_once(setup, full_fs, size):
    """The Rerun file sink blocked for good here; the scores, alarms.json and the .rrd: each fails in one line."""
    out = full_fs.mnt / "mon"
    runs = [setup / "data" / f"run-0000{i}.mcap" for i in (0, 1)]
    start = time.monotonic()
    code, err, files = full_fs(size, _cli("monitor", setup / "model", *runs, "--out", out, "--quiet"))
    _failed_with_one_line(code, err, f"no space left on device: {out}{os.sep}")
    assert time.monotonic() - start < HANG / 2
    _whole(files)
    assert "mon/monitor.rrd" not in files


def test_train_on_a_full_disk_keeps_the_earlier_checkpoint(setup, full_fs, tmp_path):
    """Room for one checkpoint, not for the next one beside it: the one written stays, whole."""
    size = (setup / "model" / "checkpoint.pt").stat().st_size
    out = full_fs.mnt / "run"
    code, err, files = full_fs(size * 3 // 2, _cli("train", setup / "data", "--out", out, "--steps", 9,
                                                   "--checkpoint-every", 3, "--validate-every", 100, *TINY))
    _failed_with_one_line(code, err, f"no space left on device: {out / 'checkpoint.pt'}")
    _whole(files)
    (tmp_path / "kept.pt").write_bytes(files["run/checkpoint.pt"])
    assert checkpoint.load(tmp_path / "kept.pt")["step"] == 3


def test_evaluate_and_rollout_on_a_full_disk_and_the_earlier_report_stays(setup, full_fs, tmp_path):
    earlier = tmp_path / "earlier"
    earlier.mkdir()
    (earlier / "r.rrd").write_bytes(b"an earlier recording")
    rollout = _cli("rollout", setup / "model", setup / "data", "--out", full_fs.mnt / "r.rrd", "--horizon", 5,
                   "--every", 5, "--samples", 2, "--overwrite", "--quiet")
    code, err, files = full_fs(16 << 10, rollout, before=earlier)
    _failed_with_one_line(code, err, f"no space left on device: {full_fs.mnt / 'r.rrd'}")
    assert files == {"r.rrd": b"an earlier recording"}
    evaluate = _cli("evaluate", setup / "model", setup / "data", "--out", full_fs.mnt / "ev", "--horizon", 10,
                    "--samples", 2, "--min-runs", 1, "--quiet")
    code, err, files = full_fs(16 << 10, evaluate)
    _failed_with_one_line(code, err, f"no space left on device: {full_fs.mnt / 'ev'}{os.sep}")
    _whole(files)
    assert "ev/metrics.json" not in files


@pytest.mark.parametrize("workers", [1, 2])
def test_simulate_on_a_full_disk_names_the_run_file_and_keeps_the_complete_runs(full_fs, workers):
    """The MCAP writer's buffered writes raise an error that names no file: it names the run's file here."""
    out = full_fs.mnt / "c"
    code, err, files = full_fs(160 << 10, _cli("simulate", "cstr", "--runs", 6, "--steps", 200, "--wavelengths",
                                               64, "--workers", workers, "--out", out, "--quiet"))
    _failed_with_one_line(code, err, f"no space left on device: {out}{os.sep}run-0000")
    assert not [n for n in files if ".tmp-" in n], list(files)
    kept = [n for n in files if n.endswith(".mcap")]
    assert kept, "some runs fit before the disk filled"
    from plants.recording import read  # every run file that is there is whole
    for name in kept:
        path = full_fs.mnt.parent / "kept.mcap"
        path.write_bytes(files[name])
        assert len(read(path).channel("/cstr/sensors")) == 200


# --- without privileges: a file-size limit ---------------------------------------------------------------------

def _limited(limit: int):
    def preexec() -> None:
        default_sigint()
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return preexec


def test_writes_past_a_file_size_limit_are_one_line_and_leave_no_cut_file(setup, tmp_path):
    """Past the limit the Rerun file sink left a cut monitor.rrd under its final name and monitor exited 0;
    torch.save said 'unexpected pos'."""
    env, out = _env(tmp_path), tmp_path / "mon"
    runs = [setup / "data" / f"run-0000{i}.mcap" for i in (0, 1)]
    res = subprocess.run(_cli("monitor", setup / "model", *runs, "--out", out, "--quiet"), capture_output=True,
                         text=True, env=env, timeout=HANG, preexec_fn=_limited(32 << 10))
    _failed_with_one_line(res.returncode, res.stderr, f"file too large: {out / 'monitor.rrd'}")
    files = {p.name: p.read_bytes() for p in out.iterdir()}
    assert sorted(files) == ["alarms.json", "run-00000.scores.csv", "run-00001.scores.csv"]
    _whole(files)
    size = (setup / "model" / "checkpoint.pt").stat().st_size
    res = subprocess.run(_cli("train", setup / "data", "--out", tmp_path / "run", "--steps", 2, *TINY),
                         capture_output=True, text=True, env=env, timeout=HANG, preexec_fn=_limited(size // 2))
    _failed_with_one_line(res.returncode, res.stderr, f"file too large: {tmp_path / 'run' / 'checkpoint.pt'}")
    left = sorted(p.name for p in (tmp_path / "run").iterdir())
    assert [n for n in left if not n.startswith("events.out.tfevents.")] == ["config.json", "metrics.jsonl"], left
