"""Foreign MCAP files (ROS 2 bags, Foxglove-SDK and other writers' protobuf or JSON logs), read by topic and field path.

A field path names one numeric leaf, or one fixed-length numeric array, of a topic's messages: the topic, a dot,
then the field names from the message's root, dotted (``/joint_states.position``,
``/imu.angular_velocity.x``, ``/arm_controller/commands.data``). A selection of a nested message takes every
numeric leaf below it, in schema order, each named by its own path. An array contributes one column per element
(``position[0]``, ``position[1]``, ...); arrays must have one length throughout a file.

:func:`list_topics` says what a file holds; :func:`decode` reads the chosen field paths into columns, vectorised
where the encoding has a fixed layout. Time alignment of topics with different rates is :mod:`.resample`'s.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..base import METADATA_NAME, RecordingError
from .fieldtree import FieldPathError, Unreadable, column_names, leaves, resolve
from .jsonfields import JsonSchema
from .mcapscan import indexed, opened, walk
from .protofields import ProtoSchema

__all__ = ["Decoded", "FieldPathError", "NumericField", "Survey", "TopicInfo", "decode", "list_topics",
           "TopicDecoder", "split_field_path", "survey"]


def split_field_path(path: str) -> tuple[str, str]:
    """'/joint_states.position' -> ('/joint_states', 'position'); the topic is everything before the first dot
    after the last slash (ROS 2 topic names hold no dots). A bare topic gives field ''."""
    slash = path.rfind("/")
    dot = path.find(".", slash + 1)
    if dot < 0:
        return path, ""
    return path[:dot], path[dot + 1:]


@dataclass
class NumericField:
    """One selectable numeric field path of a topic: its path below the message root (``position``,
    ``angular_velocity.x``), the element count (1 for a scalar; the array length, or None where it varies across
    messages or is not known without reading them) and the schema's type name (``float64``, ``int32``, ...)."""

    path: str
    size: int | None
    type: str


@dataclass
class TopicInfo:
    """What one topic of a file holds: schema name and encoding (``ros2msg``, ``ros2idl``, ``protobuf``,
    ``jsonschema``), message encoding (``cdr``, ``protobuf``, ``json``), message count, median rate (Hz, from
    log times; None for fewer than 2 messages), whether its messages carry a ROS ``header.stamp``, and its
    numeric field paths."""

    topic: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    messages: int
    rate_hz: float | None
    has_header_stamp: bool
    fields: list[NumericField] = field(default_factory=list)
    note: str = ""
    """Why the topic has no fields to choose (an encoding not read, a schema that does not parse); else ''."""


@dataclass
class Decoded:
    """One topic's chosen fields, decoded: log_time_ns (n,) int64 in file order sorted by time, header_stamp_ns
    (n,) int64 where the messages carry ``header.stamp`` (else None), and columns: the column names (``position[0]``
    ... for arrays, the path for scalars) mapped to (n,) float64 values, in selection then schema order."""

    topic: str
    log_time_ns: np.ndarray
    header_stamp_ns: np.ndarray | None
    columns: dict[str, np.ndarray]
    damaged: list[str] = field(default_factory=list)
    """The file's damaged spans that were left out (``decode(..., damaged="skip")``), one line each."""
    truncated: bool = False
    """The file ends mid-write (no footer); what was complete is here."""

    def __len__(self) -> int:
        return len(self.log_time_ns)

    @property
    def t_ns(self) -> np.ndarray:
        """The stamps alignment uses: ``header.stamp`` where present, ``log_time`` otherwise."""
        return self.header_stamp_ns if self.header_stamp_ns is not None else self.log_time_ns


@dataclass
class Survey:
    """What :func:`survey` found in one file: its topics, the MCAP header's profile and library, the log time
    range, whether it has this project's metadata record, and its damage (from the spans read)."""

    path: str
    topics: list[TopicInfo]
    profile: str = ""
    library: str = ""
    start_ns: int | None = None
    end_ns: int | None = None
    worldmodel: bool = False
    truncated: bool = False
    damaged: list[str] = field(default_factory=list)


def list_topics(path) -> list[TopicInfo]:
    """Every topic of an MCAP file with its schema, encodings, message count, median rate, header stamp and
    numeric field paths (see :func:`survey`). Raises RecordingError for a missing or non-MCAP file."""
    return survey(path).topics


def survey(path) -> Survey:
    """Describe one MCAP file by topic without decoding it whole: where its summary (checked against its CRC)
    has chunk indexes, message indexes and statistics that agree, the counts and rates come from the message
    indexes and only each topic's first chunk is read (for array lengths); otherwise every record is read and
    checked (:func:`..integrity.walk`). Array sizes are those of each topic's first message."""
    path = Path(path)
    with opened(path) as (f, size, header):
        scan = indexed(f, size)
        if scan is None:
            scan = walk(path, f, size)
    topics, start, end = [], None, None
    for topic, ids in _by_topic(scan.channels).items():
        times = np.sort(np.concatenate([scan.times.get(c, np.zeros(0, np.int64)) for c in ids]))
        if len(times):
            start = int(times[0]) if start is None else min(start, int(times[0]))
            end = int(times[-1]) if end is None else max(end, int(times[-1]))
        channel = scan.channels[ids[0]]
        schema = scan.schemas.get(channel.schema_id)
        first = next((scan.first[c] for c in ids if c in scan.first), None)
        topics.append(_topic_info(topic, channel, schema, times, first))
    return Survey(str(path), topics, header[0], header[1], start, end, METADATA_NAME in scan.metadata_names,
                  scan.truncated, scan.damaged)


def decode(path, selection: dict[str, list[str]], damaged: str = "error") -> dict[str, Decoded]:
    """Read the chosen field paths of each topic (selection: topic -> paths below the message root, '' for
    every numeric leaf but a ROS header) into float64 columns, with log times and header stamps, messages sorted
    by log time. Every record is read and checked: damaged ``"error"`` raises RecordingError naming the first
    damaged span, ``"skip"`` leaves damaged spans out and lists them in each result's ``damaged``.
    Raises FieldPathError (a RecordingError and a ValueError; one line naming the topic, the path and what the
    topic has) for a path that names no numeric field or an array whose length changes; RecordingError for a
    missing topic, an encoding that is not read, or messages that do not decode."""
    if damaged not in ("error", "skip"):
        raise ValueError(f"damaged must be 'error' or 'skip', not {damaged!r}")
    path = Path(path)
    with opened(path) as (f, size, _):
        walked = walk(path, f, size)
    if walked.damaged and damaged == "error":
        more = f" (and {len(walked.damaged) - 1} more damaged span(s))" if len(walked.damaged) > 1 else ""
        raise RecordingError(f"{path}: damaged {walked.damaged[0]}{more}; leave the file out, or read the rest")
    by_topic = _by_topic(walked.channels)
    t0 = min((m.log_time for ms in walked.messages.values() for m in ms[:1]), default=0)
    out = {}
    for topic, paths in selection.items():
        ids = by_topic.get(topic)
        if ids is None:
            raise RecordingError(f"{path}: no topic {topic}; it has {', '.join(sorted(by_topic)) or 'none'}")
        if len({walked.channels[c].schema_id for c in ids}) > 1:
            raise RecordingError(f"{path}: topic {topic} is written with more than one schema; it cannot be read "
                                 f"as one series")
        channel = walked.channels[ids[0]]
        decoder = TopicDecoder(path, topic, channel, walked.schemas.get(channel.schema_id), paths, t0)
        msgs = sorted((m for c in ids for m in walked.messages.get(c, [])), key=lambda m: m.log_time)
        got = decoder.decode(msgs)
        got.damaged, got.truncated = list(walked.damaged), walked.truncated
        out[topic] = got
    return out


class TopicDecoder:
    """The chosen field paths of one topic's messages, decoded batch by batch into a :class:`Decoded` each
    (:func:`decode` reads a file's messages in one batch; a follower of a growing file gives it each poll's new
    ones). The paths are resolved at the first message (it fixes array lengths); a later batch whose arrays have
    other lengths is a FieldPathError. ``t0``: the log time (ns) that the times in error messages count from
    (default: the first message's). RecordingError (one line, starting ``name:``) for a topic whose encoding is
    not read, or messages that do not decode."""

    def __init__(self, name, topic: str, channel, schema, paths: list[str], t0: int | None = None):
        reader, note = _reader(topic, channel, schema)
        if reader is None:
            raise RecordingError(f"{name}: topic {topic}: {note}")
        self.name, self.topic, self.reader, self.paths, self.t0 = name, topic, reader, list(paths), t0
        self.leaves: list | None = None
        self.widths: dict[str, int] = {}

    def decode(self, msgs) -> Decoded:
        """The messages ``msgs`` (MCAP Message records, in the order to keep), decoded."""
        datas = [m.data for m in msgs]
        log = np.fromiter((m.log_time for m in msgs), dtype=np.int64, count=len(msgs))
        if self.t0 is None and len(log):
            self.t0 = int(log[0])
        try:
            if self.leaves is None:
                self.leaves = self._resolve(self.reader.sizes(datas[0]) if datas else {})
            values, stamps = self.reader.extract(self.leaves, datas, (log - (self.t0 or 0)) / 1e9)
        except FieldPathError as exc:
            raise FieldPathError(f"{self.name}: {exc}") from None
        except (Unreadable, ValueError) as exc:
            raise RecordingError(f"{self.name}: topic {self.topic}: {exc}") from None
        columns = {}
        for leaf in self.leaves:
            width = values[leaf.path].shape[1]
            if len(log) and self.widths.setdefault(leaf.path, width) != width:
                raise FieldPathError(f"{self.name}: field {self.topic}.{leaf.path}: an array whose length changes "
                                     f"within the file ({self.widths[leaf.path]} values in the first message, "
                                     f"{width} in the message at t = {(log[0] - self.t0) / 1e9:.9g} s); only "
                                     f"arrays of one length are read")
            columns.update(zip(column_names(leaf, width), values[leaf.path].T.copy()))
        return Decoded(self.topic, log, stamps, columns)

    def _resolve(self, sizes: dict[str, int]) -> list:
        skip = ("header.",) if self.reader.has_header_stamp else ()
        found, seen = [], set()
        for p in self.paths or [""]:
            for leaf in resolve(self.topic, self.reader.tree, p, sizes, skip):
                if leaf.path not in seen:
                    seen.add(leaf.path)
                    found.append(leaf)
        return found


def _topic_info(topic: str, channel, schema, times: np.ndarray, first: bytes | None) -> TopicInfo:
    diffs = np.diff(times)
    median = float(np.median(diffs)) if len(diffs) else 0.0
    info = TopicInfo(topic, schema.name if schema else "", schema.encoding if schema else "",
                     channel.message_encoding, len(times), 1e9 / median if median > 0 else None, False)
    reader, info.note = _reader(topic, channel, schema)
    if reader is None:
        return info
    info.has_header_stamp = reader.has_header_stamp
    sizes = reader.sizes(first) if first is not None else {}
    for leaf in leaves(reader.tree):
        if leaf.numeric and not (reader.has_header_stamp and leaf.path.startswith("header.")):
            info.fields.append(NumericField(leaf.path, leaf.size if leaf.size is not None else sizes.get(leaf.path),
                                            leaf.type.split("[")[0]))
    return info


def _reader(topic: str, channel, schema):
    """The field reader of a channel (:class:`.cdr.RosSchema`, :class:`.protofields.ProtoSchema`,
    :class:`.jsonfields.JsonSchema`) and '', or None and why it has none."""
    enc, kind = channel.message_encoding, schema.encoding if schema is not None else ""
    try:
        if enc == "cdr" and kind in ("ros2msg", "ros2idl"):
            from .cdr import RosSchema  # rosbags' parsers: imported where a file has ROS 2 topics

            return RosSchema(topic, schema.name, kind, schema.data.decode("utf-8")), ""
        if enc == "protobuf" and kind == "protobuf":
            return ProtoSchema(topic, schema.name, schema.data), ""
        if enc == "json" and kind == "jsonschema":
            return JsonSchema(topic, schema.name, schema.data), ""
    except Exception as exc:  # noqa: BLE001 - a schema that does not parse: listed without fields
        return None, f"its {kind} schema {schema.name} does not parse ({type(exc).__name__}: {exc})"[:300]
    what = f"schema encoding {kind!r}" if schema is not None else "no schema"
    return None, (f"message encoding {enc!r} with {what} is not read (read: cdr with ros2msg or ros2idl, "
                  f"protobuf, json with jsonschema)")


def _by_topic(channels: dict) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for cid in sorted(channels):
        out.setdefault(channels[cid].topic, []).append(cid)
    return out
