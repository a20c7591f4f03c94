"""Every recording of a ``worldmodel monitor`` call through the monitor, one run after the other: a finished file
or a growing one (:mod:`.stream`), a recording read whole, or a foreign file followed segment by segment
(:mod:`.follow_segments`); :func:`to_monitor` says which of these the files are for a model.
"""

from __future__ import annotations

from pathlib import Path

from plants.recording.foreign.resample import Source, is_field_path
from worldmodel.data.loader import read_runs, source_of
from worldmodel.errors import DataError

from .follow_segments import FieldPathFile, follow_segments
from .score import Calibration
from .stream import ReadConfig, RunMonitor, run_through, scores_path


def monitor_runs(paths, model, cal: Calibration, describe: dict, scores_dir: Path, cfg: ReadConfig = ReadConfig(),
                 device: str = "cpu", save=None):
    """Monitor the recordings ``paths`` one after the other (``cfg.follow``: the one path as it grows), each run's
    scores into ``scores_dir/<run>.scores.csv``; yields each run (a :class:`RunMonitor`, closed) when it is done.
    An item of ``paths`` may be a Recording read whole (a foreign file's aligned run, ``data.loader.read_runs``),
    or, with ``cfg.follow``, a :class:`.follow_segments.FieldPathFile`: a foreign file followed as it grows, each
    of its segments one run (:func:`.follow_segments.follow_segments`).

    save(summaries): the summaries of the runs so far (``RunMonitor.summary``, the last one as it stands) after
    every change and when a run ends, also when it ends with an error (but a full disk: nothing more is written).
    A run of which not one step could be scored is a DataError, after its summary is saved.
    """
    summaries: list[dict] = []
    for path in paths:
        if isinstance(path, FieldPathFile):
            yield from follow_segments(path, model, cal, describe, scores_dir, cfg, device, save, summaries)
            continue
        run = RunMonitor(path, model, cal, describe, device, cfg.stall_steps, cfg.stall_seconds,
                         csv_path=scores_path(scores_dir, path), damaged="skip" if cfg.follow else "error")
        yield run_through(run, cfg, save, summaries)


def to_monitor(files: list, data_cfg, follow: bool, checkpoint) -> list:
    """What to monitor (the items of :func:`monitor_runs`): the files, or, where the model was trained on files
    read by field path (its DataConfig ``data_cfg`` has field paths or a clock), their aligned runs read whole
    (``data.loader.read_runs``), or with ``follow`` the one file followed as it grows, aligned by the stored field
    paths and clock, a run per segment (a :class:`.follow_segments.FieldPathFile`). DataError, naming
    ``checkpoint``, where the model stores no clock to follow by."""
    by_path = data_cfg.rate_hz is not None or any(is_field_path(n) for n in (*data_cfg.obs, *data_cfg.action))
    if follow:
        if not by_path:
            return files
        if data_cfg.rate_hz is None:
            raise DataError(f"{checkpoint}: the model stores no clock rate for its field paths; monitor the "
                            f"finished file without --follow")
        try:
            source = Source(tuple(data_cfg.obs), tuple(data_cfg.action), data_cfg.rate_hz, data_cfg.gap_periods)
        except ValueError as exc:
            raise DataError(f"{checkpoint}: {exc}") from None
        return [FieldPathFile(Path(files[0]), source)]
    if not by_path and source_of(files, data_cfg) is None:
        return files
    return read_runs(files, data_cfg)
