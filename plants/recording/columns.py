"""Observation columns and the sample clock: what each column of a (T, O) array is, and when each row was sampled.

A :class:`Column` is one field of one channel, flattened: ``(topic, field, size, unit)``; size is the product of the
field's shape (a (3, 4) field takes 12 columns, row-major, as ``Channel.matrix`` lays them out). :class:`Columns`
is their ordered tuple, in channel then field order, made once where the data is read (:meth:`Columns.of_recording`)
or where a checkpoint stores it (:meth:`Columns.of`, the stored form ``[[topic, field, size], ...]``, unchanged
since the first checkpoints), and handed on from the reader through training data, evaluation, the monitor and
Rerun. Every consumer asks it for what it needs instead of parsing the triples again; the label schemes:

- :meth:`Columns.fields`: ``"topic/field"`` per field, with its column slice (the monitor's per-field scores,
  alarms and events);
- :meth:`Columns.labels`: ``"topic.field"`` or ``"topic.field[k]"`` per column (evaluation, metrics.json);
- :meth:`Columns.dimensions`: ``(column, k)`` per column, k None for a scalar field (Rerun builds its entity
  paths and series names from these, in its own module);
- :func:`group_name`: the topic as a name, ``'/cstr/sensors' -> 'cstr_sensors'`` (the model's decoder groups and
  Rerun's entity groups).

The sample clock: :func:`sample_period_s` is the one place the sample period (seconds) is found, from the run's
metadata (``sample_period_s``) where the plant wrote it, else from the median step of the time stamps;
``Recording.sample_period_s`` and ``Episode.sample_period_s`` carry it, with the stamps ``t_ns`` (int64 ns).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np


def group_name(topic: str) -> str:
    """The topic as a name: '/cstr/sensors' -> 'cstr_sensors', '/obs' -> 'obs' ('obs' for an empty one)."""
    return topic.strip("/").replace("/", "_").replace(".", "_") or "obs"


def sample_period_s(metadata: dict | None, t_ns) -> float:
    """The sample period, seconds: the metadata's ``sample_period_s`` if it has one, else the median difference of
    the stamps t_ns (n,) int64 ns, else (fewer than two stamps) 1.0."""
    if metadata and metadata.get("sample_period_s") is not None:
        return float(metadata["sample_period_s"])
    t_ns = np.asarray(t_ns)
    return float(np.median(np.diff(t_ns))) / 1e9 if len(t_ns) > 1 else 1.0


@dataclass(frozen=True)
class Column:
    """One field of one channel: ``size`` consecutive columns of the observation array, in ``unit``.

    The unit is carried where the columns come from a recording, and left out of comparisons (and of the stored
    form), so columns read from a checkpoint equal those read from the recordings it was trained on."""

    topic: str
    field: str
    size: int
    unit: str = dataclasses.field(default="", compare=False)

    @property
    def key(self) -> tuple[str, str]:
        return self.topic, self.field


@dataclass(frozen=True)
class Columns:
    """The observation columns in order: ``width`` columns in all, field ``c`` at ``slices[c.key]``."""

    columns: tuple[Column, ...]

    @classmethod
    def of(cls, stored) -> "Columns":
        """From a checkpoint's stored form [[topic, field, size], ...] (lists or tuples, a unit as a fourth item
        optional), or a sequence of :class:`Column`; a Columns is returned as it is."""
        if isinstance(stored, Columns):
            return stored
        return cls(tuple(c if isinstance(c, Column) else Column(str(c[0]), str(c[1]), int(c[2]),
                                                                 *(str(u) for u in c[3:4])) for c in stored))

    @classmethod
    def of_specs(cls, specs) -> "Columns":
        """The fields of channels (``ChannelSpec``), in channel then field order, with their units."""
        return cls(tuple(Column(s.topic, f.name, f.size, f.unit) for s in specs for f in s.fields))

    @classmethod
    def of_recording(cls, rec, topics) -> "Columns":
        """The fields of ``rec``'s channels ``topics`` (a ``plants.recording.Recording``), in channel then field
        order, with their units."""
        return cls.of_specs([rec.channel(t).spec for t in topics])

    def stored(self) -> list[list]:
        """The checkpoint's form: [[topic, field, size], ...] (no units)."""
        return [[c.topic, c.field, c.size] for c in self.columns]

    def __iter__(self):
        return iter(self.columns)

    def __len__(self) -> int:
        return len(self.columns)

    @property
    def width(self) -> int:
        """O: the number of columns."""
        return sum(c.size for c in self.columns)

    def spans(self) -> list[tuple[Column, slice]]:
        """(column, its slice of the ``width`` columns), in order."""
        out, start = [], 0
        for c in self.columns:
            out.append((c, slice(start, start + c.size)))
            start += c.size
        return out

    @property
    def slices(self) -> dict[tuple[str, str], slice]:
        """(topic, field) -> its columns."""
        return {c.key: s for c, s in self.spans()}

    @property
    def topics(self) -> tuple[str, ...]:
        """The channels, in column order, each once."""
        return tuple(dict.fromkeys(c.topic for c in self.columns))

    @property
    def groups(self) -> dict[str, slice]:
        """topic -> the columns of its fields (one channel's fields are adjacent)."""
        out: dict[str, slice] = {}
        for c, s in self.spans():
            out[c.topic] = slice(out[c.topic].start if c.topic in out else s.start, s.stop)
        return out

    def of_topic(self, topic: str) -> "Columns":
        """The columns of one channel."""
        return Columns(tuple(c for c in self.columns if c.topic == topic))

    @property
    def units(self) -> dict[tuple[str, str], str]:
        """(topic, field) -> unit ('' where not known)."""
        return {c.key: c.unit for c in self.columns}

    def fields(self) -> list[tuple[str, slice]]:
        """("topic/field", its column slice) of every field: the monitor's field names."""
        return [(f"{c.topic}/{c.field}", s) for c, s in self.spans()]

    def dimensions(self) -> list[tuple[Column, int | None]]:
        """(column, index within its field) of each of the ``width`` columns; the index is None for a scalar."""
        return [(c, None if c.size == 1 else k) for c in self.columns for k in range(c.size)]

    def labels(self) -> list[str]:
        """One label per column, "topic.field" or "topic.field[k]": evaluation's dimension names."""
        return [f"{c.topic}.{c.field}" if k is None else f"{c.topic}.{c.field}[{k}]" for c, k in self.dimensions()]
