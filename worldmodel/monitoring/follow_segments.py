"""Following a foreign file (a ROS 2 bag, another writer's MCAP) that is still being recorded, for a model trained
on such files by field path: :class:`plants.recording.foreign.follow.ForeignFollower` reads and aligns it as it
grows, and each of its segments goes through the monitor (:class:`.stream.RunMonitor`, its CSV and summary) as
one run, named as the file mode names the segments of the finished file (``.runs.monitor_runs`` with a
:class:`FieldPathFile`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from plants.recording import RecordingError
from plants.recording.foreign.follow import ForeignFollower
from plants.recording.foreign.resample import Source

from worldmodel.errors import DataError
from .score import Calibration
from .stream import ReadConfig, RunMonitor, run_through, scores_path


@dataclass(frozen=True)
class FieldPathFile:
    """A file to follow that is read by field path (a model trained on foreign files): its path and the
    :class:`plants.recording.foreign.resample.Source` (field paths and clock) stored with the model."""

    path: Path
    source: Source


def follow_segments(item: FieldPathFile, model, cal: Calibration, describe: dict, scores_dir: Path,
                    cfg: ReadConfig, device: str = "cpu", save=None, summaries: list[dict] | None = None):
    """Follow a foreign file as it grows (:class:`plants.recording.foreign.follow.ForeignFollower`), each of its
    segments one run, as the file mode reads it: the first named after the file, and renamed
    ``FILE#segment-1`` (its CSV ``<run>-segment-1.scores.csv``) when a second one begins; it is yielded once its
    name is final (the second began, or the stream ended), the later ones when they end. Between segments, and
    before the first, it polls like :func:`.stream.follow` (idle for cfg.idle_timeout s: the stream ends). A file
    of which no segment began is a DataError."""
    summaries = [] if summaries is None else summaries
    stream = ForeignFollower(item.path, item.source, damaged="skip")
    first: tuple[int, RunMonitor] | None = None
    try:
        k = 0
        while True:
            more = _next_segment(stream, k, cfg)
            if k == 1:  # the first run's name is final now: the file's, or FILE#segment-1 if a second began
                i, run0 = first
                if more:
                    run0.rename(f"{item.path}#segment-1", scores_dir)
                    summaries[i] = run0.summary()
                yield run0
            if not more:
                break
            seg = stream.segment(k)
            run = RunMonitor(seg, model, cal, describe, device, cfg.stall_steps, cfg.stall_seconds,
                             csv_path=scores_path(scores_dir, seg.path))
            if k == 0:
                first = (len(summaries), run)
                run_through(run, cfg, save, summaries)
            else:
                yield run_through(run, cfg, save, summaries)
            k += 1
    finally:
        stream.close()
    if first is None:
        if save is not None:
            save(summaries)
        problems = stream.take_problems()
        why = problems[0] if problems else f"{item.path}: {stream.why_unscored()}"
        raise DataError(f"{why}; not one step could be scored")


def _next_segment(stream: ForeignFollower, k: int, cfg: ReadConfig) -> bool:
    """Poll ``stream`` until its segment ``k`` has begun (True) or it ended without (False)."""
    last_bytes = time.monotonic()
    while stream.started <= k:
        if stream.ended:
            return False
        if stream.read().new_bytes:
            last_bytes = time.monotonic()
        if stream.started > k or stream.ended:
            continue
        if time.monotonic() - last_bytes > cfg.idle_timeout:
            if stream.file is None:
                raise RecordingError(f"{stream.path}: no such file (no new data for {cfg.idle_timeout:g} s)")
            stream.end()
            continue
        time.sleep(cfg.poll_seconds)
    return True
