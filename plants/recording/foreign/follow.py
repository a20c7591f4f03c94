"""Follow a foreign MCAP file (a ROS 2 bag, another writer's log) while it is being recorded, aligned to one
clock as :mod:`.resample` aligns a finished one.

:class:`ForeignFollower` reads the file as :class:`..own.follow.Follower` reads this project's (at each poll the
complete records and chunks past the last offset, every chunk's CRC checked, a writer's ``NAME.tmp-PID`` file
while ``NAME`` does not exist, a tail that is not complete yet left for the next poll, damage reported), decodes
the chosen field paths of the new messages (:class:`.topics.TopicDecoder`) and aligns them as they come
(:class:`LiveAlignment`) by :func:`.resample.align`'s rules:

- the ticks are ``start + k / rate_hz``, ``start`` the latest first stamp of the chosen topics (the first tick at
  which every topic has a value: the file mode's anchor too, so that a file followed while it grows and the same
  file read finished give the same ticks); stamps count from the earliest first stamp;
- a tick ``t`` is final once every chosen topic has a message stamped after ``t`` (then the last value at or before
  ``t``, its age and the silence around it are known), or the stream has ended or gone idle (then the ticks up to
  the earliest last stamp are, as in the file mode). Until then it waits: a topic that has delivered nothing
  holds every tick back, no value is invented;
- a topic silent for longer than its gap limit (:func:`.resample.gap_limit_ns`) behind the newest stamp of the
  chosen topics has a gap: the ticks after its last message are dropped and the segment ends (when the topic
  comes back, a new segment starts). A segment of fewer than ``min_ticks`` ticks is dropped.

:meth:`ForeignFollower.segment` gives each segment as a follower of its own, whose updates carry the aligned
channels (:func:`.resample.aligned_spec`) as samples at the ticks, the held values and their age
(``resample.AGE``), as :func:`.resample.recordings` builds a finished file's segments.

Where following can differ from reading the finished file: a topic's median period (in its gap limit) and
whether its header stamps are set at all are judged from its messages so far (from its first batch, for the
stamps); a message that arrives after the ticks past its stamp were final (stamps far out of order between
topics), or stamped before its topic's first one, cannot change those ticks or the anchor.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from mcap.records import Channel as McapChannel
from mcap.records import Message, Schema

from ..base import RecordingError
from ..own.follow import Follower, Update
from .topics import Decoded, FieldPathError, TopicDecoder
from .resample import AGE, SEGMENT, Source, aligned_spec, gap_limit_ns, held_data, median_period_ns, stamps_of, \
    topics


class _Reader(Follower):
    """:class:`..own.follow.Follower`'s reading of records, for the chosen topics of any writer: each poll's new
    messages of a topic are decoded into one :class:`.topics.Decoded` (collected in ``decoded``)."""

    def __init__(self, path, selection: dict[str, list[str]], damaged: str):
        super().__init__(path, damaged)
        self.selection = selection
        self._known: dict[int, McapChannel] = {}
        self._decoders: dict[str, tuple[int, TopicDecoder]] = {}
        self.decoded: list[Decoded] = []

    def _inner(self, record, pending: dict, up: Update) -> None:
        if isinstance(record, Message):
            channel = self._known.get(record.channel_id)
            if channel is not None:
                if channel.topic in self._decoders:
                    pending.setdefault(channel.topic, []).append(record)
                    self.messages += 1
            elif self._orphans is not None:  # declared in a damaged chunk: wait for the summary's channel record
                self._orphans.setdefault(record.channel_id, []).append(record)
        elif isinstance(record, Schema):
            self._schemas[record.id] = record
        elif isinstance(record, McapChannel) and record.id not in self._known:
            self._known[record.id] = record
            if record.topic in self.selection:
                self._declare(record)
            for m in (self._orphans or {}).pop(record.id, []):
                self._inner(m, pending, up)

    def _declare(self, channel: McapChannel) -> None:
        name = self.file or self.path
        if channel.topic in self._decoders:
            if self._decoders[channel.topic][0] != channel.schema_id:
                raise RecordingError(f"{name}: topic {channel.topic} is written with more than one schema; it "
                                     f"cannot be read as one series")
            return
        decoder = TopicDecoder(name, channel.topic, channel, self._schemas.get(channel.schema_id),
                               self.selection[channel.topic])
        self._decoders[channel.topic] = (channel.schema_id, decoder)

    def _decode(self, pending: dict[str, list[Message]], up: Update) -> None:
        for topic, msgs in pending.items():
            msgs.sort(key=lambda m: m.log_time)
            try:
                self.decoded.append(self._decoders[topic][1].decode(msgs))
            except FieldPathError:
                raise
            except RecordingError as exc:  # payloads that do not decode: damage, which ends the stream
                self._damage(up, str(exc))


@dataclass
class _Topic:
    """One topic's messages not yet passed by the ticks (sorted by stamp; the one held at the last final tick
    and those after it), and every stamp so far (for its median period)."""

    role: str
    stamps: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    columns: dict[str, np.ndarray] | None = None
    kind: str | None = None
    first: int | None = None
    history: list[np.ndarray] = field(default_factory=list)
    _period: int | None = None

    def period_ns(self) -> int | None:
        if len(self.history) > 1 or self._period is None:
            self.history = [np.sort(np.concatenate(self.history))]
            self._period = median_period_ns(self.history[0])
        return self._period


@dataclass
class Piece:
    """Final ticks of one segment: ticks (n,) ns absolute; per topic the held values (column -> (n,)) and their
    age (n,) seconds."""

    segment: int
    ticks: np.ndarray
    values: dict[str, dict[str, np.ndarray]]
    ages: dict[str, np.ndarray]


class LiveAlignment:
    """:func:`.resample.align`'s alignment, done as the messages come (module docstring). ``roles``: topic ->
    "observation" | "action"; :meth:`add` each decoded batch, :meth:`ready` the ticks that became final."""

    def __init__(self, roles: dict[str, str], period_ns: int, gap_periods: float = 3.0, min_ticks: int = 2):
        self.topics = {t: _Topic(r) for t, r in roles.items()}
        self.period, self.gap_periods, self.min_ticks = int(period_ns), gap_periods, max(1, min_ticks)
        self.start: int | None = None
        self.origin: int | None = None
        self.next = 0
        """The index of the next tick to decide."""
        self.segments = 0
        """Segments started (of at least ``min_ticks`` ticks)."""
        self.closed = 0
        """Segments ended: those before this index get no more ticks."""
        self._stretch: list[Piece] = []  # valid ticks of a stretch not yet min_ticks long
        self._open = False
        self.ended = False

    def add(self, d: Decoded) -> None:
        tp = self.topics[d.topic]
        if not len(d):
            return
        if tp.kind is None:  # the first batch says which stamps the topic has (resample.stamps_of)
            t, tp.kind = stamps_of(d)
        else:
            t = np.asarray(d.header_stamp_ns if tp.kind == "header.stamp" else d.log_time_ns, np.int64)
        cols = {k: np.asarray(v, np.float64) for k, v in d.columns.items()}
        if tp.columns is None:
            tp.first = int(t.min())
            stamps, columns = t, cols
        else:
            stamps = np.concatenate([tp.stamps, t])
            columns = {k: np.concatenate([tp.columns[k], cols[k]]) for k in tp.columns}
        order = np.argsort(stamps, kind="stable")
        tp.stamps, tp.columns = stamps[order], {k: v[order] for k, v in columns.items()}
        tp.history.append(t)

    def waiting_for(self) -> list[str]:
        """The topics that have delivered no message yet."""
        return [t for t, tp in self.topics.items() if tp.first is None]

    def _limit(self, tp: _Topic) -> float:
        return gap_limit_ns(self.period, tp.period_ns(), self.gap_periods)

    def ready(self, ended: bool = False) -> list[Piece]:
        """The ticks that are final now (``ended``: the stream is over, every tick that can be is), by segment."""
        if self.ended:
            return []
        self.ended = ended
        if self.waiting_for():
            return self._close([]) if ended else []
        if self.start is None:
            self.start = max(tp.first for tp in self.topics.values())
            self.origin = min(tp.first for tp in self.topics.values())
        last = {t: int(tp.stamps[-1]) for t, tp in self.topics.items()}
        newest, low = max(last.values()), self.gap_periods * self.period
        bounds = []
        for t, tp in self.topics.items():
            silent = not ended and newest - last[t] > low and newest - last[t] > self._limit(tp)
            bounds.append(last[t] if ended else newest if silent else last[t] - 1)
        first = self.start + self.next * self.period
        n = max(0, (min(bounds) - first) // self.period + 1)
        ticks = first + self.period * np.arange(n, dtype=np.int64)
        self.next += n
        valid, idx = np.ones(n, bool), {}
        for t, tp in self.topics.items():
            i = np.searchsorted(tp.stamps, ticks, side="right") - 1
            after = ticks > tp.stamps[i]
            nxt = np.minimum(i + 1, len(tp.stamps) - 1)
            step, more = tp.stamps[nxt] - tp.stamps[i], i + 1 < len(tp.stamps)
            gap = more & after & (step > low)
            if gap.any():
                gap &= step > self._limit(tp)
            valid &= ~(gap | (after & ~more))  # inside a gap, or after the last message of a silent topic
            idx[t] = i
        out = self._segments(ticks, valid, idx)
        if n:
            for t, tp in self.topics.items():  # what the next ticks can still hold: from the last one held
                keep = int(idx[t][-1])
                tp.stamps, tp.columns = tp.stamps[keep:], {k: v[keep:] for k, v in tp.columns.items()}
        return self._close(out) if ended else out

    def _segments(self, ticks: np.ndarray, valid: np.ndarray, idx: dict) -> list[Piece]:
        out: list[Piece] = []
        edges = np.flatnonzero(np.diff(np.r_[-1, valid.astype(np.int8), -1]))
        for a, b in zip(edges[:-1].tolist(), edges[1:].tolist()):
            if not valid[a]:
                self._close(out)
                continue
            piece = Piece(-1, ticks[a:b], {t: {k: v[i[a:b]] for k, v in self.topics[t].columns.items()}
                                          for t, i in idx.items()},
                          {t: (ticks[a:b] - self.topics[t].stamps[i[a:b]]) / 1e9 for t, i in idx.items()})
            self._stretch.append(piece)
            if not self._open and sum(len(p.ticks) for p in self._stretch) >= self.min_ticks:
                self._open, self.segments = True, self.segments + 1
            if self._open:
                out.extend(replace(p, segment=self.segments - 1) for p in self._stretch)
                self._stretch = []
        return out

    def _close(self, out: list[Piece]) -> list[Piece]:
        """The stretch so far ends: a segment that was open closes, a shorter stretch is dropped."""
        if self._open:
            self.closed = self.segments
        self._open, self._stretch = False, []
        return out


class ForeignFollower:
    """A foreign file followed by the field paths and clock of ``source`` (``source.rate_hz`` must be set), read
    segment by segment (module docstring). Not thread-safe; close it when done."""

    def __init__(self, path: str | os.PathLike, source: Source, damaged: str = "skip"):
        if source.rate_hz is None:
            raise ValueError("following a file read by field path needs the clock's rate (rate_hz)")
        self.path, self.source = Path(path), source
        self.reader = _Reader(path, source.selection(), damaged)
        roles = {t: "observation" for t in topics(source.obs)} | {t: "action" for t in topics(source.action)}
        self.period = int(round(1e9 / source.rate_hz))
        self.alignment = LiveAlignment(roles, self.period, source.gap_periods, source.min_ticks)
        self.specs: dict[str, tuple] = {}
        self._queues: dict[int, list[Piece]] = {}
        self._problems: list[str] = []
        self.ended = False

    @property
    def file(self) -> Path | None:
        return self.reader.file

    @property
    def incomplete_bytes(self) -> int:
        return self.reader.incomplete_bytes

    @property
    def started(self) -> int:
        """Segments that have begun."""
        return self.alignment.segments

    def read(self) -> Update:
        """Poll the file, decode and align what arrived; the update's ``new_bytes``, ``problems`` and
        ``finished`` (the stream ended: its footer, or damage that ends it)."""
        up = self.reader.poll() if not self.ended else Update(finished=True)
        for d in self.reader.decoded:
            if d.topic not in self.specs:
                self.specs[d.topic] = aligned_spec(str(self.path), d.topic, self.alignment.topics[d.topic].role,
                                                   list(d.columns))
            self.alignment.add(d)
        self.reader.decoded.clear()
        self._problems += up.problems
        self.ended = self.ended or up.finished
        self._place(self.alignment.ready(self.ended))
        return up

    def end(self) -> None:
        """No more data will be read (the writer went idle): every tick that can be final is."""
        self.reader.finished = self.ended = True
        self._place(self.alignment.ready(True))

    def _place(self, pieces: list[Piece]) -> None:
        for p in pieces:
            self._queues.setdefault(p.segment, []).append(p)

    def why_unscored(self) -> str:
        """Why no segment began (for an error line)."""
        silent = self.alignment.waiting_for()
        if silent:
            return f"no message of {', '.join(silent)} arrived"
        return (f"no stretch of {self.alignment.min_ticks} ticks at {self.source.rate_hz:g} Hz where every chosen "
                f"topic has a recent value")

    def take_problems(self) -> list[str]:
        out, self._problems = self._problems, []
        return out

    def take(self, segment: int) -> list[Piece]:
        return self._queues.pop(segment, [])

    def metadata(self) -> dict:
        obs = [t for t in topics(self.source.obs)]
        act = [t for t in topics(self.source.action)]
        return {"plant": "foreign", "file": str(self.path), "sample_period_s": self.period / 1e9,
                "observation_channels": obs, "action_channels": act,
                "source": replace(self.source, rate_hz=1e9 / self.period).to_dict(),
                "start_time_ns": self.alignment.origin}

    def segment(self, k: int) -> "SegmentFollower":
        """Segment ``k`` (from 0; it must have begun) as a follower."""
        return SegmentFollower(self, k)

    def close(self) -> None:
        self.reader.close()


class SegmentFollower:
    """One segment of a :class:`ForeignFollower`'s file, with :class:`..own.follow.Follower`'s interface: each
    :meth:`poll` reads the file (while the segment is open) and gives the segment's new ticks as samples of the
    aligned channels; the update that ends the segment (a gap, or the end of the stream) is ``finished``. Its
    ``path``: the file for the first segment, ``FILE#segment-K`` (K from 1) for the later ones."""

    def __init__(self, stream: ForeignFollower, k: int):
        self.stream, self.k = stream, k
        self.path = str(stream.path) if k == 0 else f"{stream.path}{SEGMENT}{k + 1}"
        self.channels = {t: spec for t, (spec, _) in stream.specs.items()}
        self.metadata = stream.metadata()
        self._sent = self._done = False

    @property
    def file(self) -> Path | None:
        return self.stream.file

    @property
    def incomplete_bytes(self) -> int:
        return self.stream.incomplete_bytes

    @property
    def finished(self) -> bool:
        return self._done

    @finished.setter
    def finished(self, value: bool) -> None:
        """Set: the stream ends here (the monitor stopped waiting for it)."""
        if value and not self.stream.ended:
            self.stream.end()

    def poll(self) -> Update:
        if self._done:
            return Update(finished=True)
        up = Update()
        if self.k >= self.stream.alignment.closed and not self.stream.ended:
            up.new_bytes = self.stream.read().new_bytes
        up.problems = self.stream.take_problems()
        if not self._sent:
            up.metadata, up.channels, self._sent = self.metadata, dict(self.channels), True
        pieces = self.stream.take(self.k)
        if pieces:
            ticks = np.concatenate([p.ticks for p in pieces])
            origin = self.stream.alignment.origin
            for t, (spec, groups) in self.stream.specs.items():
                cols = {c: np.concatenate([p.values[t][c] for p in pieces]) for c in pieces[0].values[t]}
                data = held_data(spec, groups, cols, np.arange(len(ticks)))
                data[AGE] = np.concatenate([p.ages[t] for p in pieces])
                up.samples[t] = (ticks - origin, data)
        up.finished = self._done = self.k < self.stream.alignment.closed
        return up

    def close(self) -> None:
        pass
