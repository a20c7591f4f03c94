"""One run through the online monitor, from the bytes of its recording to scored steps and events.

:class:`RunMonitor` reads what arrived (:class:`plants.recording.own.follow.Follower`, also for a finished file), checks
the channels against the model's, aligns them into steps (:class:`worldmodel.monitoring.align.Aligner`), notes gaps
as events (a channel that stops or comes back, NaN readings, a file that ends mid-record, damage), holds the last
action where one is missing, scores the steps (:class:`.online.OnlineMonitor`, which fills missing readings from the
prior's prediction) and appends one line per step to a CSV file (whole lines only, also on a full disk:
``outputs.append``). :func:`run_through` reads one to its end, or follows a growing file (:func:`follow`);
:func:`.runs.monitor_runs` takes a list of recordings through it one after the other; a run of which not one step
could be scored (nothing decodes) is a DataError.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plants.recording import Columns, Recording, RecordingError
from plants.recording.columns import sample_period_s
from plants.recording.own.follow import Follower, Update
from plants.recording.run import matrix
from plants.recording.foreign.resample import split_segment

from worldmodel.errors import DataError
from worldmodel.outputs import NoSpaceError, append, writing
from . import clock
from .align import Aligner
from .online import OnlineMonitor


CSV_HEADER = "step,t_s,kl,score,smoothed,threshold,flag\n"
"""The scores CSV's columns, the same for every plant: t_s is the recording's time (log_time), seconds."""


def run_name(recording) -> str:
    """A run's name: its file's name without ``.mcap``; a segment's (``FILE#segment-K``) with ``-segment-K``."""
    file, k = split_segment(recording.path if isinstance(recording, Recording) else recording)
    return Path(file).name.removesuffix(".mcap") + (f"-segment-{k}" if k is not None else "")


def scores_path(scores_dir, recording) -> Path:
    """The scores CSV of the recording ``recording`` (a path, or a Recording read whole) in ``scores_dir``:
    ``<run>.scores.csv``."""
    return Path(scores_dir) / f"{run_name(recording)}.scores.csv"


class RecordedFollower:
    """A recording read whole (a foreign file's aligned run, :mod:`plants.recording.foreign.resample`) as a finished
    stream: its first poll gives every channel, sample and event, as :class:`plants.recording.own.follow.Follower`'s
    would for a closed file."""

    def __init__(self, rec: Recording):
        self.rec, self.file, self.finished, self.incomplete_bytes = rec, rec.path, False, 0
        self.channels: dict = {}
        self.metadata = rec.metadata

    def poll(self) -> Update:
        if self.finished:
            return Update(finished=True)
        self.finished = True
        self.channels = {t: c.spec for t, c in self.rec.channels.items()}
        samples = {t: (np.asarray(c.t_ns), {f.name: np.asarray(c.data[f.name]) for f in c.spec.fields})
                   for t, c in self.rec.channels.items()}
        return Update(self.metadata, dict(self.channels), samples, list(self.rec.events), finished=True, new_bytes=1)

    def close(self) -> None:
        pass


class RunMonitor:
    """One run through the monitor: read what arrived (:class:`plants.recording.own.follow.Follower`), align the
    channels into steps, fill gaps and note them as events, score, and append the scores to a CSV file."""

    def __init__(self, path, model, cal, describe: dict, device: str = "cpu", stall_steps: int = 20,
                 stall_seconds: float = 5.0, csv_path: Path | None = None, damaged: str = "error"):
        if isinstance(path, Recording):  # read whole already (a foreign file's run)
            self.path, self.name, self.follower = Path(path.path), run_name(path), RecordedFollower(path)
        elif hasattr(path, "poll"):  # a follower already (a segment of a followed foreign file)
            self.path, self.name, self.follower = Path(path.path), run_name(path.path), path
        else:
            self.path, self.name = Path(path), run_name(path)
            self.follower = Follower(path, damaged)  # "skip": a damaged chunk becomes an event and the run goes on
        self.model, self.cal = model, cal
        self.columns = Columns.of(describe["columns"])
        self.obs_topics, self.action_topics = list(describe["obs_topics"]), list(describe["action_topics"])
        self.monitor = OnlineMonitor(model, cal, self.columns, device)
        self.stall = (stall_steps, stall_seconds)
        self.aligner = None
        self._early: list[tuple[str, np.ndarray, np.ndarray]] = []  # samples that came before every channel did
        self.t_ns: list[np.ndarray] = []
        self.events: list[dict] = []
        self.ground_truth: list[dict] = []
        self._bad: dict[str, bool] = {}
        self._last_action = model.act_mean.double().cpu().numpy()
        self.done = False
        self.csv_path = csv_path
        if csv_path is not None:
            with writing(csv_path):
                try:
                    Path(csv_path).write_text(CSV_HEADER)
                except OSError:
                    Path(csv_path).unlink(missing_ok=True)
                    raise

    # --- reading ---------------------------------------------------------------------------------------------
    def poll(self):
        """Read and score what arrived: (the follower's update, steps scored now)."""
        up = self.follower.poll()
        if isinstance(self.follower, RecordedFollower) and up.new_bytes:  # a foreign file read whole: its warnings
            rec = self.follower.rec
            for line in rec.warnings:
                self._event("damaged" if line.startswith(f"{rec.path}: damaged") else "truncated", line, None)
        for topic, spec in up.channels.items():
            self._check_channel(topic, spec)
        for e in up.events:
            self.ground_truth.append({k: v for k, v in e.items() if k != "topic"} | clock.stamp(e["t_s"], self.minutes))
        for line in up.problems:
            self._event("damaged", line, None)
        for topic, (t_ns, cols) in up.samples.items():
            if topic in self.obs_topics or topic in self.action_topics:
                self._early.append((topic, t_ns, matrix(self.follower.channels[topic], cols)))
        if self.aligner is None and (up.finished or all(t in self.follower.channels for t in self._required)):
            missing = [t for t in self._required if t not in self.follower.channels]
            if missing:
                raise DataError(f"{self.path}: no channel {', '.join(missing)} (the model reads "
                                f"{', '.join(self._required)})")
            self._make_aligner()
        if self.aligner is not None:
            for item in self._early:
                self.aligner.add(*item)
            self._early.clear()
            if up.finished:
                self.aligner.finish()
        steps = self._score() if self.aligner is not None else 0
        self.done = up.finished
        return up, steps

    def read_finished(self) -> None:
        """Read a file that is not growing any more to its end (a truncated one up to its last whole record)."""
        while not self.done:
            if not self.poll()[0].new_bytes and not self.done:
                self.stop("the file ends before its footer (truncated, or its writer stopped)")

    def stop(self, reason: str) -> None:
        """End a stream that did not finish: what is buffered is scored, the reason becomes an event."""
        if self.follower.file is None:
            raise RecordingError(f"{self.path}: no such file ({reason})")
        n = self.follower.incomplete_bytes
        self.follower.finished = True
        self.poll()
        more = f"; it ends mid-record ({n} bytes of an incomplete record)" if n else ""
        self._event("truncated", f"{reason}{more}; scored its {len(self)} complete steps", None)
        self.done = True

    def rename(self, path: str, scores_dir: Path) -> None:
        """Name the run after ``path`` from now on (a followed file's first segment, once a second one begins:
        ``FILE#segment-1``, as the file mode names it); its scores CSV is renamed with it."""
        self.path, self.name = Path(path), run_name(path)
        if self.csv_path is not None:
            new = scores_path(scores_dir, path)
            os.replace(self.csv_path, new)
            self.csv_path = new

    @property
    def _required(self) -> list[str]:
        return self.obs_topics + self.action_topics

    def _check_channel(self, topic: str, spec) -> None:
        if topic not in self.obs_topics:
            return
        have, want = Columns.of_specs([spec]), self.columns.of_topic(topic)
        if have != want:
            fmt = lambda cs: ", ".join(f"{c.field}[{c.size}]" for c in cs)  # noqa: E731
            raise DataError(f"{self.path}: channel {topic} has fields {fmt(have)}; the model reads {fmt(want)}")

    def _make_aligner(self) -> None:
        sizes = {t: self.columns.of_topic(t).width for t in self.obs_topics}
        for t in self.action_topics:
            sizes[t] = sum(f.size for f in self.follower.channels[t].fields)
        if sum(sizes[t] for t in self.action_topics) != self.model.spec.action_size:
            raise DataError(f"{self.path}: its actions have {sum(sizes[t] for t in self.action_topics)} values; the "
                            f"model takes {self.model.spec.action_size}")
        self.aligner = Aligner(sizes, *self.stall)

    # --- scoring ---------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.monitor.filter.t

    def _event(self, kind: str, message: str, step: int | None, channel: str | None = None) -> None:
        e = {"kind": kind, "message": message, "step": step}
        if step is not None and self.t_ns:
            t_all = np.concatenate(self.t_ns)
            e.update(clock.stamp(t_all[min(step, len(t_all) - 1)] / 1e9, self.minutes))
        if channel:
            e["channel"] = channel
        self.events.append(e)

    def _score(self) -> int:
        st = self.aligner.ready()
        n = len(st)
        if not n:
            return 0
        t0 = len(self)
        self.t_ns.append(st.t_ns)
        for e in st.events:
            step = t0 + int(np.searchsorted(st.t_ns, round(e["t_s"] * 1e9)))
            self._event(e["kind"], e["message"], step, e["topic"])
        obs = np.concatenate([st.rows[t] for t in self.obs_topics], 1)
        present = np.concatenate([np.repeat(st.present[t][:, None], st.rows[t].shape[1], 1)
                                  for t in self.obs_topics], 1)
        action = np.concatenate([st.rows[t] for t in self.action_topics], 1)
        a_ok = np.concatenate([np.repeat(st.present[t][:, None], st.rows[t].shape[1], 1)
                               for t in self.action_topics], 1) & np.isfinite(action)
        self._finite_events(obs, present, action, t0, st.t_ns)
        for i in range(n):  # a missing or non-finite action: the last one held
            action[i] = np.where(a_ok[i], action[i], self._last_action)
            self._last_action = action[i]
        t_s = st.t_ns / 1e9
        self.monitor.minutes = self.minutes
        out = self.monitor.extend(obs, action, t_s, present)
        if self.csv_path is not None:
            thr = self.cal.threshold
            append(self.csv_path, "".join(f"{t0 + i},{t_s[i]:.15g},{out['kl'][i]:.10g},{out['score'][i]:.10g},"
                                          f"{out['smoothed'][i]:.10g},{thr:.10g},{int(out['flag'][i])}\n"
                                          for i in range(n)))
        return n

    def _finite_events(self, obs, present, action, t0: int, t_ns) -> None:
        named = [(n, obs[:, c], present[:, c.start]) for n, c in self.columns.fields()]
        named.append(("/".join(self.action_topics) + " (action)", action, np.ones(len(action), bool)))
        for name, values, here in named:
            bad = here & ~np.isfinite(values.reshape(len(values), -1)).all(1)
            prev = self._bad.get(name, False)
            changes = np.flatnonzero(np.diff(np.r_[prev, bad].astype(np.int8)))
            for i in changes.tolist():
                now_bad = bool(bad[i])
                t = clock.label(t_ns[i] / 1e9, self.minutes)
                msg = (f"{name}: non-finite readings from t = {t} (filled in from the model's prediction, "
                       f"left out of the score)" if now_bad else f"{name}: finite readings again at t = {t}")
                self._event("nan" if now_bad else "finite_again", msg, t0 + i, name)
            self._bad[name] = bool(bad[-1]) if len(bad) else prev

    # --- results ---------------------------------------------------------------------------------------------
    def series(self, key: str) -> np.ndarray:
        return self.monitor.series(key)

    def threshold_series(self) -> np.ndarray:
        return np.full(len(self), self.cal.threshold)

    @property
    def minutes(self) -> bool:
        """The recording's plant counts minutes (``clock.in_minutes``): its times get minutes beside seconds."""
        return clock.in_minutes(self.follower.metadata)

    @property
    def dt_s(self) -> float:
        """The sample period, seconds: the recording's metadata's, else the median step of the stamps so far."""
        t = np.concatenate(self.t_ns) if self.t_ns else np.zeros(0)
        return sample_period_s(self.follower.metadata, t)

    def summary(self) -> dict:
        return {"path": str(self.path), "name": self.name, "steps": len(self), "finished": bool(self.done),
                "clock": {"sample_period_s": self.dt_s, "minutes": self.minutes},
                "alarms": self.monitor.alarms(open_end=not self.done),
                "events": sorted(self.events, key=lambda e: (e["step"] is None, e["step"] or 0)),
                "ground_truth": list(self.ground_truth)}

    def close(self) -> None:
        self.follower.close()


# --- several runs, or one that is still being written ------------------------------------------------------------

@dataclass(frozen=True)
class ReadConfig:
    """How the monitor reads its recordings."""

    follow: bool = False
    """The one recording may still be being written (or not exist yet): score it as it grows."""
    poll_seconds: float = 0.5
    """Following: seconds between reads."""
    idle_timeout: float = 60.0
    """Following: stop after this many seconds without new bytes."""
    stall_steps: int = 20
    """A channel this many samples behind the others (and silent for ``stall_seconds``) has stopped."""
    stall_seconds: float = 5.0


def follow(run: RunMonitor, cfg: ReadConfig, changed=None) -> None:
    """Poll ``run`` every cfg.poll_seconds until its recording ends or no new bytes came for cfg.idle_timeout s
    (then the run is stopped with that reason); changed(): after every poll that scored steps or found events or
    damage."""
    last_bytes = time.monotonic()
    while True:
        got, steps = run.poll()
        if got.new_bytes:
            last_bytes = time.monotonic()
        if (steps or got.events or got.problems) and changed is not None:
            changed()
        if run.done:
            return
        if time.monotonic() - last_bytes > cfg.idle_timeout:
            run.stop(f"no new data for {cfg.idle_timeout:g} s")
            return
        time.sleep(cfg.poll_seconds)


def run_through(run: RunMonitor, cfg: ReadConfig, save, summaries: list[dict]) -> RunMonitor:
    """Read and score ``run`` to its end (following it with ``cfg.follow``), its summary the last of
    ``summaries``; closes it."""
    summaries.append(run.summary())

    def changed() -> None:
        summaries[-1] = run.summary()
        if save is not None:
            save(summaries)

    full = False
    try:
        if cfg.follow:
            follow(run, cfg, changed)
        else:
            run.read_finished()
    except NoSpaceError:
        full = True
        raise
    finally:
        if not full:
            changed()
        run.close()
    if not len(run):
        raise DataError(_unscored(run))
    return run


def _unscored(run: RunMonitor) -> str:
    """The error of a run of which not one step could be scored: its first damage (or its end), else why."""
    why = [e["message"] for e in run.events if e["kind"] == "damaged"] or \
        [e["message"] for e in run.events if e["kind"] == "truncated"]
    if not why:
        return f"{run.path}: not one step could be scored (no sample of every channel the model reads)"
    first = why[0] if why[0].startswith(str(run.path)) else f"{run.path}: {why[0]}"
    more = f" (and {len(why) - 1} more problems)" if len(why) > 1 else ""
    return f"{first}{more}; not one step could be scored"
