"""Progress off a terminal: plain lines now and then (a real subprocess with its stderr piped), bars on a terminal
(the same command on a pseudo-terminal), none with --quiet."""

from __future__ import annotations

import fcntl
import os
import pty
import re
import struct
import subprocess
import termios


from conftest import BIN, worldmodel

TRAIN = ["--steps", "30", "--batch", "2", "--seq", "16", "--deter", "16", "--hidden", "16", "--stoch", "4",
         "--classes", "4", "--warmup", "1", "--validate-every", "30", "--context", "4"]


def _train_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("train:")]


def test_off_a_terminal_progress_is_a_line_now_and_then(tiny_reactor, tmp_path):
    res = worldmodel("train", tiny_reactor, "--out", tmp_path / "a", *TRAIN)
    assert res.returncode == 0, res.stderr
    assert "\r" not in res.stderr and "\x1b" not in res.stderr
    lines = _train_lines(res.stderr)
    # a run shorter than the 20 s interval: where it starts and where it ends
    assert [re.match(r"train: (\d+)/30 step", line)[1] for line in lines] == ["0", "30"], res.stderr
    assert "loss=" in lines[-1]
    res = worldmodel("train", tiny_reactor, "--out", tmp_path / "b", *TRAIN, env={"WORLDMODEL_PROGRESS_SECONDS": "0"})
    assert res.returncode == 0, res.stderr
    counts = [int(re.match(r"train: (\d+)/30 step", line)[1]) for line in _train_lines(res.stderr)]
    assert len(counts) > 10 and counts == sorted(counts) and counts[-1] == 30  # whole lines, in order
    quiet = worldmodel("train", tiny_reactor, "--out", tmp_path / "c", *TRAIN, "--quiet")
    assert quiet.returncode == 0 and not _train_lines(quiet.stderr), quiet.stderr


def test_on_a_terminal_the_bar_redraws_in_place(tiny_reactor, tmp_path):
    exe = BIN / "worldmodel"
    primary, secondary = pty.openpty()
    fcntl.ioctl(secondary, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))  # a terminal 120 columns wide
    try:
        proc = subprocess.Popen([str(exe), "train", str(tiny_reactor), "--out", str(tmp_path / "t"), *TRAIN],
                                stdout=subprocess.DEVNULL, stderr=secondary, stdin=subprocess.DEVNULL)
        os.close(secondary)
        got = b""
        while True:
            try:
                chunk = os.read(primary, 65536)
            except OSError:  # the child closed the terminal
                break
            if not chunk:
                break
            got += chunk
        assert proc.wait(timeout=300) == 0, got[-2000:]
    finally:
        os.close(primary)
    text = got.decode("utf-8", "replace")
    assert "\r" in text and "train:" in text and "30/30" in text
