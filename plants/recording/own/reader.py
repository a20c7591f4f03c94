"""Read one recording of this format into numpy arrays, one column per field (columnar).

``read(path)`` loads one file (``plants.recording.read_many``, :mod:`..load`, many of them, cached). Problems raise
:class:`..base.RecordingError` with a one-line message that names the file and says what to do; every chunk's CRC
is checked (:mod:`..integrity`), and a damaged span raises, or is left out and reported where the caller asks for
that; a truncated file is read up to its last complete chunk and flagged.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from mcap.records import Channel as McapChannel
from mcap.records import Message, Metadata, Schema

from .. import codec, integrity
from ..base import MAGIC, METADATA_NAME, RecordingError, check_magic, decode_metadata, unsupported_compression
from ..run import Channel, Recording
from ..schema import ChannelSpec, message_class_from_schema
from .writer import FORMAT_VERSION


def check_version(path: str | os.PathLike, metadata: dict) -> None:
    """Raise RecordingError unless the recording's format version (decoded ``metadata``) is one this reader reads."""
    version = str(metadata.get("format_version", ""))
    if version.split(".")[0] != FORMAT_VERSION.split(".")[0]:
        raise RecordingError(f"{path}: recording format version {version or '(none)'} is not supported "
                             f"(this reader reads {FORMAT_VERSION.split('.')[0]}.x); re-record it or upgrade")


def channel_spec(path, channel: McapChannel, schema: Schema | None) -> ChannelSpec | None:
    """The layout of a channel as its metadata and schema record give it (field numbers and types from the
    schema); None for a channel without a ``fields`` list (another tool's, such as the Foxglove log). Raises
    RecordingError, one line naming the file and the channel, where the channel is not one this reader decodes."""
    meta = dict(channel.metadata)
    if "fields" in meta and (schema is None or schema.encoding != "protobuf" or channel.message_encoding != "protobuf"):
        what = (f"message encoding {channel.message_encoding!r}" if channel.message_encoding != "protobuf" else
                "no schema" if schema is None else f"schema encoding {schema.encoding!r}")
        raise RecordingError(f"{path}: channel {channel.topic} has {what}; channels with a field list are protobuf "
                             f"with a FileDescriptorSet schema (docs/recording-format.md)")
    try:
        return ChannelSpec.from_metadata(channel.topic, schema.name if schema else "", meta,
                                         schema.data if schema else None)
    except ValueError as exc:
        raise RecordingError(f"{path}: {exc} (docs/recording-format.md)") from None


DAMAGED = ("error", "skip")
"""What :func:`read` does with a damaged span: raise, or leave it out, read the rest and report it."""


def read(path: str | os.PathLike, topics: list[str] | None = None, check_finite: bool = True,
         damaged: str = "error") -> Recording:
    """Read one recording. topics: the numeric channels to require and decode (default: all of them).

    Every chunk's CRC is checked, and the summary section's (and the data section's, where its writer stored
    one). damaged: what a damaged span (a chunk that fails its CRC or does not decompress or parse, a damaged
    record length, a summary that fails its CRC) does: ``"error"`` raises RecordingError naming the first one,
    ``"skip"`` leaves it out, reads everything else and lists it in ``Recording.damaged`` and ``warnings``.
    Raises RecordingError for a missing or non-MCAP file, an unknown format version, missing channels, or
    (with check_finite) NaN/inf values in a numeric channel. A truncated file (no footer) is read up to its last
    complete record and flagged ``truncated``.
    """
    if damaged not in DAMAGED:
        raise ValueError(f"damaged must be one of {', '.join(DAMAGED)}, not {damaged!r}")
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    size = path.stat().st_size
    with open(path, "rb") as f:
        check_magic(path, f.read(len(MAGIC)))
        try:
            walked = integrity.walk(f, size)
        except integrity.UnsupportedCompression as exc:
            raise unsupported_compression(path, exc) from None
    truncated = walked.truncated

    schemas: dict[int, Schema] = {}
    channels: dict[int, McapChannel] = {}
    messages: dict[int, list[Message]] = {}
    metadata_raw: dict[str, str] | None = None
    for record in walked.summary_records + walked.records:  # the summary's copies first, for damaged chunks
        if isinstance(record, Message):
            messages.setdefault(record.channel_id, []).append(record)
        elif isinstance(record, McapChannel):
            channels[record.id] = record
        elif isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Metadata) and record.name == METADATA_NAME:
            metadata_raw = dict(record.metadata)
    topic_of = {c.id: c.topic for c in channels.values()}
    spans = [d.describe(topic_of) for d in walked.damage]
    if spans and (damaged == "error" or metadata_raw is None):
        more = f" (and {len(spans) - 1} more damaged span(s))" if len(spans) > 1 else ""
        raise RecordingError(f"{path}: damaged {spans[0]}{more}; re-record the run or leave the file out")
    if metadata_raw is None:
        if truncated:
            raise RecordingError(f"{path}: damaged MCAP file with nothing readable (it ends before its "
                                 f"'{METADATA_NAME}' metadata record)")
        raise RecordingError(f"{path}: MCAP file without a '{METADATA_NAME}' metadata record: not a worldmodel "
                             f"recording (see docs/recording-format.md)")
    metadata = decode_metadata(metadata_raw)
    check_version(path, metadata)

    rec = Recording(str(path), metadata, {}, truncated=truncated, damaged=spans)
    rec.warnings.extend(f"{path}: damaged {d}; left out" for d in spans)
    by_topic = {c.topic: c for c in channels.values()}
    for c in channels.values():
        rec.message_counts[c.topic] = len(messages.get(c.id, []))
        rec.schemas[c.topic] = schemas[c.schema_id].name if c.schema_id in schemas else ""
    wanted = list(by_topic) if topics is None else list(topics)
    missing = [t for t in wanted if t not in by_topic]
    if missing:
        raise RecordingError(f"{path}: missing channel(s) {', '.join(missing)}; it has "
                             f"{', '.join(sorted(by_topic)) or 'none'}")

    for topic in wanted:
        c = by_topic[topic]
        spec = channel_spec(path, c, schemas.get(c.schema_id))
        if spec is None:
            if topics is not None:
                raise RecordingError(f"{path}: channel {topic} carries no worldmodel field list")
            continue
        msgs = messages.get(c.id, [])
        t_ns = np.fromiter((m.log_time for m in msgs), dtype=np.int64, count=len(msgs))
        if len(t_ns) > 1 and np.any(np.diff(t_ns) < 0):
            order = np.argsort(t_ns, kind="stable")
            msgs, t_ns = [msgs[i] for i in order], t_ns[order]
        if spec.role == "event" or not spec.numeric:
            cls = message_class_from_schema(spec.message, schemas[c.schema_id].data)
            for m in msgs:
                msg = cls.FromString(m.data)
                rec.events.append({"topic": topic, "t_s": m.log_time / 1e9,
                                   **{f.name: getattr(msg, f.name) for f in spec.fields}})
            continue
        try:
            data = codec.decode(spec, [m.data for m in msgs])
        except Exception as exc:  # noqa: BLE001 - foreign or damaged payloads
            raise RecordingError(f"{path}: channel {topic} does not decode as {spec.message}: {exc}") from None
        rec.channels[topic] = Channel(spec, t_ns, data)
        if check_finite and spec.role in ("observation", "action", "state", "reward"):
            for name, values in data.items():
                if not len(values):  # a channel declared without messages
                    continue
                bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
                if bad.any():
                    first = t_ns[np.argmax(bad)] / 1e9
                    raise RecordingError(f"{path}: channel {topic} field {name} has non-finite (NaN/inf) values "
                                         f"in {int(bad.sum())} messages, first at t = {first:.1f} s")
    rec.events.sort(key=lambda e: e["t_s"])
    if truncated:
        n = min((len(c) for c in rec.channels.values()), default=0)
        rec.warnings.append(f"{path} is truncated (incomplete write); recovered {n} complete messages per channel")
    return rec


