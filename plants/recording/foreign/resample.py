"""Topics at their own rates, aligned to one sample clock: foreign MCAP files as this project's recordings.

The clock ticks every ``1 / rate_hz`` seconds (``rate_hz`` given, else the slowest observation topic's median
rate), from the latest first stamp of the chosen topics to the earliest last one. At every tick ``t_k``:

- an observation is the topic's last message at or before ``t_k`` (sample and hold); its age ``t_k - stamp``
  (seconds) is kept beside the values (``Channel.data[AGE]``, :func:`ages`);
- an action is likewise the last command at or before ``t_k``, and it is the action applied over
  ``[t_k, t_k+1)``: a command stamped between two ticks takes effect from the next tick. That is the recording
  format's "the action recorded at ``t_k`` is held from ``t_k`` to ``t_k+1``", with the action recorded at
  ``t_k`` being the command in force at ``t_k``.

Stamps are ``Decoded.t_ns``: ``header.stamp`` where the messages carry one (and set it: not all 0), ``log_time``
otherwise; each topic is sorted by them. A topic silent for longer than ``gap_periods`` times the clock period or its own median period
(whichever is longer) is a gap: ticks strictly inside it are dropped, and the recording splits into segments
there instead of holding a stale value across it. Ticks before every topic has a first value (or after one has
its last) are dropped likewise. Each segment of at least ``min_ticks`` ticks becomes one :class:`.Recording`
(several: paths ``FILE#segment-K``, K from 1), with stamps from the file's first chosen stamp, and metadata
``sample_period_s``, ``observation_channels``, ``action_channels``, ``source`` (:class:`Source`: the field
paths and the clock, reusable) and ``alignment`` (what was held, how old, what split the file).
"""

from __future__ import annotations

import os
import re
from dataclasses import asdict, dataclass, replace

import numpy as np

from ..base import RecordingError
from ..run import Channel, Recording
from ..schema import ChannelSpec, FieldSpec
from . import topics as foreign

AGE = "__age_s__"
"""The key of an aligned channel's data that holds, per tick, the age (s) of the message held there. Not a field
of the channel's spec: ``Channel.matrix`` and the training columns leave it out."""
SEGMENT = "#segment-"
"""What joins a file's path and a segment's number (from 1) in the path of a recording of one of its segments."""
MESSAGE = "foreign.Aligned"
"""The message name of aligned channels (they are built here, never written)."""


@dataclass(frozen=True)
class Source:
    """How foreign files are read: observation and action field paths (``/topic.field``, or a bare ``/topic``
    for every numeric leaf), the clock (Hz; None: the slowest observation topic's median rate, per file) and the
    gap rule. Its :meth:`to_dict` is what a recording's ``source`` metadata and a cache key hold."""

    obs: tuple[str, ...]
    action: tuple[str, ...]
    rate_hz: float | None = None
    gap_periods: float = 3.0
    min_ticks: int = 2

    def __post_init__(self) -> None:
        if not self.obs:
            raise ValueError("choose the observation field paths (--obs /topic.field ...)")
        if not self.action:
            raise ValueError("choose the action field paths (--action /topic.field ...)")
        if self.rate_hz is not None and not (np.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"the rate must be a positive number of Hz, got {self.rate_hz!r}")
        if not self.gap_periods > 0:
            raise ValueError(f"gap_periods must be > 0, got {self.gap_periods!r}")
        both = set(topics(self.obs)) & set(topics(self.action))
        if both:
            raise ValueError(f"topic {sorted(both)[0]} is in both the observations and the actions; a topic is one "
                             f"or the other")

    def selection(self, which: str = "all") -> dict[str, list[str]]:
        """topic -> field paths below its root ('' = every numeric leaf), for ``foreign.decode``."""
        paths = {"obs": self.obs, "action": self.action, "all": self.obs + self.action}[which]
        out: dict[str, list[str]] = {}
        for p in paths:
            topic, fld = foreign.split_field_path(p)
            out.setdefault(topic, [])
            if fld not in out[topic]:
                out[topic].append(fld)
        return out

    def to_dict(self) -> dict:
        return {"obs": list(self.obs), "action": list(self.action), **{k: v for k, v in asdict(self).items()
                                                                         if k not in ("obs", "action")}}

    @classmethod
    def of(cls, value) -> "Source":
        if isinstance(value, Source):
            return value
        return cls(**{**value, "obs": tuple(value["obs"]), "action": tuple(value["action"])})


def topics(paths) -> list[str]:
    """The topics of field paths, in order, each once."""
    return list(dict.fromkeys(foreign.split_field_path(p)[0] for p in paths))


def is_field_path(name: str) -> bool:
    """Whether a --obs / --action entry names a field below a topic (``/joint_states.position``)."""
    return foreign.split_field_path(name)[1] != ""


def median_period_ns(t_ns: np.ndarray) -> int | None:
    """The median step of sorted stamps (ns), None for fewer than two."""
    return int(np.median(np.diff(t_ns))) if len(t_ns) > 1 else None


@dataclass
class _Topic:
    topic: str
    role: str
    t_ns: np.ndarray
    columns: dict[str, np.ndarray]
    period_ns: int | None
    stamps: str


def stamps_of(decoded: foreign.Decoded) -> tuple[np.ndarray, str]:
    """The stamps a topic is aligned by and what they are: ``Decoded.t_ns``, but log_time where every header
    stamp is 0 (a publisher that leaves ``header.stamp`` unset)."""
    if decoded.header_stamp_ns is None:
        return np.asarray(decoded.log_time_ns, np.int64), "log_time"
    if not np.any(decoded.header_stamp_ns):
        return np.asarray(decoded.log_time_ns, np.int64), "log_time (header.stamp unset)"
    return np.asarray(decoded.header_stamp_ns, np.int64), "header.stamp"


def gap_limit_ns(period_ns: int, topic_period_ns: int | None, gap_periods: float) -> float:
    """The longest silence of a topic that is held across rather than a gap: ``gap_periods`` times the clock
    period or the topic's median period, whichever is longer."""
    return gap_periods * max(period_ns, topic_period_ns or 0)


def _prepare(decoded: foreign.Decoded, role: str) -> _Topic:
    """A topic sorted by its stamps (:func:`stamps_of`)."""
    t, stamps = stamps_of(decoded)
    order = np.argsort(t, kind="stable")
    return _Topic(decoded.topic, role, t[order], {k: np.asarray(v, np.float64)[order] for k, v in
                                                 decoded.columns.items()}, median_period_ns(t[order]), stamps)


@dataclass
class Alignment:
    """Ticks (ns, absolute) of every segment, and per topic the index of the message held at each tick."""

    period_ns: int
    clock: str
    segments: list[np.ndarray]
    held: dict[str, list[np.ndarray]]
    summary: dict


def align(obs: list[foreign.Decoded], action: list[foreign.Decoded], rate_hz: float | None = None,
          gap_periods: float = 3.0, min_ticks: int = 2, name: str = "") -> tuple[Alignment, dict[str, _Topic]]:
    """Align decoded topics to one clock (module docstring). Raises RecordingError (one line, starting ``name:``)
    where a topic is empty, the rate cannot be found, or no segment of ``min_ticks`` ticks is left."""
    tops = {d.topic: _prepare(d, "observation") for d in obs}
    tops.update({d.topic: _prepare(d, "action") for d in action})
    for tp in tops.values():
        if not len(tp.t_ns):
            raise RecordingError(f"{name}: topic {tp.topic} has no messages")
    if rate_hz is not None:
        period, clock = int(round(1e9 / rate_hz)), f"{rate_hz:g} Hz, as given"
    else:
        rated = [(tp.period_ns, tp.topic) for tp in tops.values() if tp.role == "observation"]
        if any(p is None or p <= 0 for p, _ in rated):
            bad = next(t for p, t in rated if p is None or p <= 0)
            raise RecordingError(f"{name}: topic {bad} has no rate (fewer than two distinct stamps); give --rate")
        period, slowest = max(rated)
        clock = f"{1e9 / period:.6g} Hz, the median rate of the slowest observation topic {slowest}"
    start = max(int(tp.t_ns[0]) for tp in tops.values())
    end = min(int(tp.t_ns[-1]) for tp in tops.values())
    ticks = start + period * np.arange(max(0, (end - start) // period + 1), dtype=np.int64)
    valid = np.ones(len(ticks), bool)
    held, gaps = {}, {}
    for tp in tops.values():
        idx = np.searchsorted(tp.t_ns, ticks, side="right") - 1
        limit = gap_limit_ns(period, tp.period_ns, gap_periods)
        step = np.diff(tp.t_ns)
        gap_after = np.r_[step > limit, False]  # message i is followed by a gap
        inside = gap_after[idx] & (ticks > tp.t_ns[idx])
        valid &= ~inside
        held[tp.topic] = idx
        gaps[tp.topic] = [(int(tp.t_ns[i]), int(tp.t_ns[i + 1])) for i in np.flatnonzero(gap_after[:-1])
                          if ticks[0] <= tp.t_ns[i] < ticks[-1]] if len(ticks) else []
    runs = _runs(valid)
    kept = [(a, b) for a, b in runs if b - a >= min_ticks]
    if not kept:
        longest = max((b - a for a, b in runs), default=0)
        raise RecordingError(f"{name}: no stretch of {min_ticks} ticks at {1e9 / period:.6g} Hz where every chosen "
                             f"topic has a recent value (the longest has {longest}); check the topics' times with "
                             f"'worldmodel info'")
    segments = [ticks[a:b] for a, b in kept]
    held_seg = {t: [idx[a:b] for a, b in kept] for t, idx in held.items()}
    summary = _summary(tops, period, clock, gap_periods, ticks, kept, held_seg, gaps, start)
    return Alignment(period, clock, segments, held_seg, summary), tops


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of every run of True in mask."""
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(np.int8), 0]))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


def _summary(tops, period, clock, gap_periods, ticks, kept, held, gaps, origin) -> dict:
    used = sum(b - a for a, b in kept)
    out = {"clock": clock, "rate_hz": 1e9 / period, "period_s": period / 1e9, "gap_periods": gap_periods,
           "ticks": int(used), "ticks_dropped": int(len(ticks) - used), "segments": [], "topics": {}}
    for a, b in kept:
        split = [f"{t} silent {(g1 - g0) / 1e9:.3g} s from {(g0 - origin) / 1e9:.3f} s"
                 for t, gs in gaps.items() for g0, g1 in gs if ticks[b - 1] <= g0 < (ticks[b] if b < len(ticks)
                                                                                        else np.inf)]
        out["segments"].append({"start_s": (int(ticks[a]) - origin) / 1e9, "end_s": (int(ticks[b - 1]) - origin) / 1e9,
                                "ticks": int(b - a), "ends_at": split[0] if split else "the end of the data"})
    for tp in tops.values():
        idx = np.concatenate(held[tp.topic])
        seg_ticks = np.concatenate([ticks[a:b] for a, b in kept])
        age = (seg_ticks - tp.t_ns[idx]) / 1e9
        repeats = sum(int(np.sum(np.diff(i) == 0)) for i in held[tp.topic])
        out["topics"][tp.topic] = {
            "role": tp.role, "stamps": tp.stamps, "messages": int(len(tp.t_ns)), "used": int(len(np.unique(idx))),
            "rate_hz": 1e9 / tp.period_ns if tp.period_ns else None, "held_share": repeats / max(1, len(idx)),
            "age_median_s": float(np.median(age)), "age_max_s": float(age.max()), "gaps": len(gaps[tp.topic])}
    return out


def _fields(columns: list[str]) -> list[tuple[str, list[str]]]:
    """Columns grouped into fields: ``position[0]``, ``position[1]`` ... (in order, from 0) -> field ``position``
    of shape (n,); any other column a scalar field of its own name."""
    out: list[tuple[str, list[str]]] = []
    for c in columns:
        m = re.fullmatch(r"(.+)\[(\d+)\]", c)
        if m and out and out[-1][0] == m.group(1) and int(m.group(2)) == len(out[-1][1]):
            out[-1][1].append(c)
        elif m and int(m.group(2)) == 0:
            out.append((m.group(1), [c]))
        else:
            out.append((c, [c]))
    return out


def aligned_spec(path: str, topic: str, role: str, columns: list[str]) -> tuple[ChannelSpec, list]:
    """The channel spec of an aligned topic with the columns ``columns`` (grouped into fields, see
    :func:`_fields`), and the groups (field name, its columns) that :func:`held_data` takes."""
    groups = _fields(columns)
    fields = tuple(FieldSpec(name, shape=(len(cols),) if len(cols) > 1 or cols[0] != name else ())
                   for name, cols in groups)
    return ChannelSpec(topic, MESSAGE, role, fields, doc=f"aligned from {path}"), groups


def held_data(spec: ChannelSpec, groups: list, columns: dict[str, np.ndarray], idx: np.ndarray) -> dict:
    """A channel's data at the ticks that hold the messages ``idx``: field -> (n, *shape)."""
    return {name: np.stack([columns[c][idx] for c in cols], 1) if spec.fields[i].shape else columns[cols[0]][idx]
            for i, (name, cols) in enumerate(groups)}


def recordings(path: str, al: Alignment, tops: dict[str, _Topic], source: Source) -> list[Recording]:
    """One :class:`.Recording` per segment of an alignment (module docstring)."""
    origin = min(int(tp.t_ns[0]) for tp in tops.values())
    obs_topics = [t for t, tp in tops.items() if tp.role == "observation"]
    act_topics = [t for t, tp in tops.items() if tp.role == "action"]
    specs = {t: aligned_spec(path, t, tp.role, list(tp.columns)) for t, tp in tops.items()}
    resolved = replace(source, rate_hz=1e9 / al.period_ns)
    runs = []
    n = len(al.segments)
    for k, ticks in enumerate(al.segments):
        chans = {}
        for t, tp in tops.items():
            idx = al.held[t][k]
            spec, groups = specs[t]
            data = held_data(spec, groups, tp.columns, idx)
            data[AGE] = (ticks - tp.t_ns[idx]) / 1e9
            chans[t] = Channel(spec, ticks - origin, data)
        meta = {"plant": "foreign", "file": path, "sample_period_s": al.period_ns / 1e9,
                "observation_channels": obs_topics, "action_channels": act_topics, "source": resolved.to_dict(),
                "start_time_ns": origin, "segment": {"index": k + 1, "of": n}, "alignment": al.summary}
        runs.append(Recording(f"{path}{SEGMENT}{k + 1}" if n > 1 else path, meta, chans,
                              message_counts={t: len(tp.t_ns) for t, tp in tops.items()},
                              schemas={t: MESSAGE for t in tops}))
    return runs


def ages(rec: Recording) -> dict[str, np.ndarray]:
    """topic -> (T,) seconds: the age at each tick of the message held there, for an aligned recording."""
    return {t: np.asarray(c.data[AGE]) for t, c in rec.channels.items() if AGE in c.data}


def split_segment(name: str | os.PathLike) -> tuple[str, int | None]:
    """'run.mcap#segment-2' -> ('run.mcap', 2); a plain path -> (path, None)."""
    name = str(name)
    file, sep, k = name.rpartition(SEGMENT)
    return (file, int(k)) if sep and k.isdigit() else (name, None)


def _decode(path: str, selection: dict[str, list[str]]) -> dict[str, foreign.Decoded]:
    decode = getattr(foreign, "decode", None)
    if decode is None:
        raise RecordingError(f"{path}: this installation cannot decode MCAP files by field path yet "
                             f"(plants.recording.foreign.decode is missing)")
    return decode(path, selection)


def read_foreign(path, obs, action, rate_hz: float | None = None, gap_periods: float = 3.0,
                 min_ticks: int = 2) -> list[Recording]:
    """Read the field paths ``obs`` and ``action`` of an MCAP file (any writer's; ``foreign.decode``) and align
    them to one clock: one :class:`.Recording` per segment. Raises RecordingError, one line naming the file."""
    try:
        source = Source(tuple(obs), tuple(action), rate_hz, gap_periods, min_ticks)
    except ValueError as exc:
        raise RecordingError(f"{path}: {exc}") from None
    return read_source(path, source)


def read_source(path, source: Source) -> list[Recording]:
    """:func:`read_foreign` with its arguments as a :class:`Source`."""
    path = str(path)
    decoded = _decode(path, source.selection())
    missing = [t for t in source.selection() if t not in decoded]
    if missing:
        raise RecordingError(f"{path}: no topic {', '.join(missing)}; run 'worldmodel info {path}' to see its topics")
    obs = [decoded[t] for t in source.selection("obs")]
    act = [decoded[t] for t in source.selection("action")]
    al, tops = align(obs, act, source.rate_hz, source.gap_periods, source.min_ticks, name=path)
    runs = recordings(path, al, tops, source)
    if any(d.truncated for d in decoded.values()):  # said once, on the file's first segment
        runs[0].truncated = True
        runs[0].warnings.append(truncation_warning(path, decoded))
    return runs


def truncation_warning(path: str, decoded: dict[str, foreign.Decoded]) -> str:
    """The line for a file that ends mid-write (no footer): what was recovered per topic, and what is lost."""
    counts = ", ".join(f"{topic} {len(d)}" for topic, d in decoded.items())
    times = [d.log_time_ns[[0, -1]] for d in decoded.values() if len(d)]
    span = (max(int(t[1]) for t in times) - min(int(t[0]) for t in times)) / 1e9 if times else 0.0
    return (f"{path} is truncated (incomplete write); recovered the complete messages up to {span:.1f} s of log "
            f"time ({counts}); what its writer wrote after its last complete record is lost")


def alignment_summary(path, obs, action, rate_hz: float | None = None, gap_periods: float = 3.0) -> dict:
    """What aligning ``obs`` and ``action`` of the file at ``path`` does: the clock, the segments and what ended
    each, and per topic its messages, those used, the share of ticks that repeat the previous tick's message
    (``held_share``), and the median and largest age of the values held (``worldmodel info --obs ...``)."""
    return read_foreign(path, obs, action, rate_hz, gap_periods)[0].metadata["alignment"]
