"""The records of an MCAP file of any writer, by channel: every record read and checked, or only the summary and
message indexes (for describing a large file quickly).

:func:`walk` reads every record through :func:`..integrity.walk` (chunk, summary and data CRCs; damaged spans
left out and described). :func:`indexed` reads the summary (checked against the footer's CRC), the message index
records behind each chunk (log times of every message) and each channel's first chunk (its first message), and
gives up (None) where the file lacks any of them or they disagree with the summary's statistics.
"""

from __future__ import annotations

import struct
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.opcode import Opcode
from mcap.records import Channel, Message, Metadata, Schema

from .. import integrity
from ..base import MAGIC, RecordingError, check_magic, unsupported_compression

_RECORD = struct.Struct("<BQ")
_FOOTER = struct.Struct("<BQQQI")


@dataclass
class Scan:
    """A file's schemas and channels by id, each channel's log times (int64 ns, file order) and first message's
    bytes, its metadata record names, and whether it is truncated or damaged (lines, as the reader words them)."""

    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    times: dict[int, np.ndarray]
    first: dict[int, bytes]
    metadata_names: set[str] = field(default_factory=set)
    truncated: bool = False
    damaged: list[str] = field(default_factory=list)
    messages: dict[int, list[Message]] = field(default_factory=dict)
    """Every message by channel (:func:`walk` only)."""


@contextmanager
def opened(path: Path):
    """The file open for binary reading, its size and its MCAP header's (profile, library); RecordingError for a
    missing or non-MCAP file."""
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(len(MAGIC) + 9)
        check_magic(path, head)
        yield f, size, _header(f, head)


def _header(f, head: bytes) -> tuple[str, str]:
    if len(head) < len(MAGIC) + 9 or head[len(MAGIC)] != Opcode.HEADER:
        return "", ""
    (n,) = struct.unpack_from("<Q", head, len(MAGIC) + 1)
    body = f.read(min(n, 4096))
    out, pos = [], 0
    for _ in range(2):
        if pos + 4 > len(body):
            return "", ""
        (k,) = struct.unpack_from("<I", body, pos)
        out.append(body[pos + 4:pos + 4 + k].decode("utf-8", "replace"))
        pos += 4 + k
    return out[0], out[1]


def walk(path: Path, f, size: int) -> Scan:
    """Every record of the file, checked (:func:`..integrity.walk`); damaged spans left out and listed."""
    try:
        walked = integrity.walk(f, size)
    except integrity.UnsupportedCompression as exc:
        raise unsupported_compression(path, exc) from None
    out = Scan({}, {}, {}, {}, truncated=walked.truncated)
    for record in walked.summary_records + walked.records:
        if isinstance(record, Message):
            out.messages.setdefault(record.channel_id, []).append(record)
        elif isinstance(record, Channel):
            out.channels[record.id] = record
        elif isinstance(record, Schema):
            out.schemas[record.id] = record
        elif isinstance(record, Metadata):
            out.metadata_names.add(record.name)
    topic_of = {c.id: c.topic for c in out.channels.values()}
    out.damaged = [d.describe(topic_of) for d in walked.damage]
    for cid, msgs in out.messages.items():
        out.times[cid] = np.fromiter((m.log_time for m in msgs), dtype=np.int64, count=len(msgs))
        out.first[cid] = msgs[0].data
    return out


def indexed(f, size: int) -> Scan | None:
    """The file's channels, log times and first messages from its summary and message indexes; None where it
    has no usable summary, a chunk without message indexes, or counts that differ from its statistics."""
    damage: list = []
    try:
        summary = integrity._summary(f, size, damage)  # noqa: SLF001 - the checked summary, this package's
    except Exception:  # noqa: BLE001 - a file too damaged for this path: the walk says what is wrong
        return None
    if summary is None or damage or not summary.chunks:
        return None
    out = Scan({r.id: r for r in summary.records if isinstance(r, Schema)},
               {r.id: r for r in summary.records if isinstance(r, Channel)}, {}, {})
    total = _summary_extras(f, size, out)
    times: dict[int, list[np.ndarray]] = {}
    first_chunk: dict[int, int] = {}
    for c in summary.chunks:
        if not c.message_index_length:
            return None
        f.seek(c.chunk_start_offset + c.chunk_length)
        block = f.read(c.message_index_length)
        pos = 0
        while pos + 15 <= len(block):
            op, n = _RECORD.unpack_from(block, pos)
            if op == Opcode.MESSAGE_INDEX and pos + 9 + n <= len(block) and n >= 6:
                cid, length = struct.unpack_from("<HI", block, pos + 9)
                entries = np.frombuffer(block, dtype="<u8", count=min(length, n - 6) // 8, offset=pos + 15)
                if len(entries):
                    times.setdefault(cid, []).append(entries[0::2].astype(np.int64))
                    first_chunk.setdefault(cid, c.chunk_start_offset)
            pos += 9 + n
    out.times = {cid: np.concatenate(parts) for cid, parts in times.items()}
    if total is None or total != sum(len(t) for t in out.times.values()) or not set(out.times) <= set(out.channels):
        return None
    for offset in sorted(set(first_chunk.values())):
        f.seek(offset)
        op, n = _RECORD.unpack(f.read(9))
        try:
            records = integrity.chunk_records(f.read(n))
        except (integrity.Bad, integrity.UnsupportedCompression):
            return None
        for r in records:
            if isinstance(r, Message) and first_chunk.get(r.channel_id) == offset and r.channel_id not in out.first:
                out.first[r.channel_id] = r.data
    return out


def _summary_extras(f, size: int, out: Scan) -> int | None:
    """The statistics' message count (None without a statistics record), and the metadata index's names into
    ``out``."""
    f.seek(size - len(MAGIC) - _FOOTER.size)
    _, _, start, _, _ = _FOOTER.unpack(f.read(_FOOTER.size))
    f.seek(start)
    data = f.read(size - len(MAGIC) - _FOOTER.size - start)
    pos, total = 0, None
    while pos + 9 <= len(data):
        op, n = _RECORD.unpack_from(data, pos)
        body = data[pos + 9:pos + 9 + n]
        if op == Opcode.STATISTICS and len(body) >= 8:
            (total,) = struct.unpack_from("<Q", body)
        elif op == Opcode.METADATA_INDEX and len(body) >= 20:
            (k,) = struct.unpack_from("<I", body, 16)
            out.metadata_names.add(body[20:20 + k].decode("utf-8", "replace"))
        pos += 9 + n
    return total
