"""Checked reading of MCAP bytes: every chunk's CRC, the summary section's CRC and, where its writer stored one, the
data section's CRC; damaged spans are located and left out instead of read as data.

:func:`walk` goes through one file's data section record by record and returns its schema, channel, message and
metadata records with a :class:`Damage` for every span that fails a check: a chunk that does not decompress, whose
uncompressed size or CRC differs from its header, or whose records do not parse; a record whose length runs past
the data section; a summary or data section whose CRC differs from the footer's or the DataEnd record's. The walk
goes on after a damaged chunk (the record lengths frame the file; where a length is damaged, the summary's chunk
index says where the next chunk starts). A file without its footer and closing magic is truncated, not damaged:
it is read up to its last complete record. :func:`chunk_records` opens one chunk record (also for :mod:`.own.follow`).
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from io import BytesIO

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, ChunkIndex, Message, Metadata, Schema

try:
    import zstandard
except ImportError:  # pragma: no cover - a dependency of mcap's zstd support
    zstandard = None
try:
    import lz4.frame as lz4
except ImportError:  # pragma: no cover
    lz4 = None

MAGIC = b"\x89MCAP0\r\n"
_RECORD = struct.Struct("<BQ")
_CHUNK = struct.Struct("<QQQII")  # message_start_time, message_end_time, uncompressed_size, crc, compression length
_MESSAGE = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary_start, summary_offset_start, summary_crc
_DATA_END = struct.Struct("<BQI")  # opcode, length, data_section_crc
_PARSERS = {Opcode.SCHEMA: Schema.read, Opcode.CHANNEL: Channel.read, Opcode.METADATA: Metadata.read}
_UNCOMPRESSED_LIMIT = 1 << 32
"""An uncompressed chunk size above this is damage (the writer's chunks are 64 KiB)."""


class Bad(ValueError):
    """One record or chunk does not pass its checks; the message says why (a few words)."""


class UnsupportedCompression(Exception):
    """A chunk uses a compression this installation cannot decompress (the message is its name)."""


@dataclass
class Damage:
    """A damaged span of a file, left out of what is read: what it is (``chunk 3``, ``summary section``, ...),
    why, its bytes [offset, end), and for a chunk its header's message time range and the channels it held."""

    what: str
    reason: str
    offset: int
    end: int
    start_ns: int | None = None
    end_ns: int | None = None
    channel_ids: list[int] = field(default_factory=list)

    def describe(self, topics: dict[int, str] | None = None) -> str:
        """One line: ``chunk 1 of 3 (/a, /b; messages at t = 0 to 1794 s; bytes 55884 to 109068): CRC ...``."""
        parts = []
        names = [(topics or {}).get(c, f"channel {c}") for c in self.channel_ids]
        if names:
            parts.append(", ".join(names))
        if self.start_ns is not None:
            parts.append(f"messages at t = {self.start_ns / 1e9:g} to {self.end_ns / 1e9:g} s")
        parts.append(f"bytes {self.offset} to {self.end}")
        return f"{self.what} ({'; '.join(parts)}): {self.reason}"


@dataclass
class Walk:
    """What :func:`walk` found: the data section's records in file order (damaged spans left out), a verified
    summary's schema and channel records (copies of the data section's, which stand in for any lost to damage),
    the damage, and whether the file is truncated."""

    records: list = field(default_factory=list)
    summary_records: list = field(default_factory=list)
    damage: list[Damage] = field(default_factory=list)
    truncated: bool = False


def chunk_times(content: bytes) -> tuple[int | None, int | None]:
    """The message time range in a chunk record's header (None, None where the header is cut short)."""
    if len(content) < 16:
        return None, None
    return struct.unpack_from("<QQ", content)


def chunk_records(content: bytes) -> list:
    """The schema, channel and message records inside one chunk record (``content``: the bytes after its opcode
    and length), checked: raises :class:`Bad` when the chunk does not decompress, its size or CRC differs from its
    header (a CRC of 0 means none was stored), or its records do not parse; :class:`UnsupportedCompression`."""
    if len(content) < _CHUNK.size:
        raise Bad("chunk header cut short")
    _, _, size, crc, n = _CHUNK.unpack_from(content)
    at = _CHUNK.size + n
    if at + 8 > len(content):
        raise Bad("chunk header damaged (compression name runs past the record)")
    compression = content[_CHUNK.size:at].decode("utf-8", "replace")
    (n_data,) = struct.unpack_from("<Q", content, at)
    if at + 8 + n_data > len(content):
        raise Bad("chunk header damaged (data length runs past the record)")
    data = content[at + 8:at + 8 + n_data]
    if size > _UNCOMPRESSED_LIMIT:
        raise Bad(f"chunk header damaged (uncompressed size {size})")
    data = _decompress(compression, data, size)
    if len(data) != size:
        raise Bad(f"it decompresses to {len(data)} bytes, its header says {size}")
    if crc and zlib.crc32(data) != crc:
        raise Bad("CRC mismatch: its bytes changed after they were written")
    out: list = []
    _inner_records(data, out)
    return out


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    try:
        if compression == "zstd":
            if zstandard is None:
                raise UnsupportedCompression("zstd")
            return zstandard.decompress(data, max_output_size=size)
        if compression == "lz4":
            if lz4 is None:
                raise UnsupportedCompression("lz4")
            return lz4.decompress(data)
    except UnsupportedCompression:
        raise
    except Exception as exc:  # noqa: BLE001 - any decompression failure is damage
        raise Bad(f"it does not decompress ({compression}: {exc})") from None
    if compression:
        raise UnsupportedCompression(compression)
    return data


def _inner_records(data: bytes, out: list) -> None:
    pos, end = 0, len(data)
    while pos < end:
        if pos + 9 > end:
            raise Bad(f"a record header inside it is cut short at byte {pos}")
        op, n = _RECORD.unpack_from(data, pos)
        body, stop = pos + 9, pos + 9 + n
        if stop > end:
            raise Bad(f"a record inside it runs past its end (byte {pos}, length {n})")
        if op == Opcode.MESSAGE:
            if n < _MESSAGE.size:
                raise Bad(f"a message inside it is cut short (byte {pos})")
            cid, seq, log_time, publish_time = _MESSAGE.unpack_from(data, body)
            out.append(Message(cid, log_time, data[body + _MESSAGE.size:stop], publish_time, seq))
        elif op in _PARSERS:
            out.append(_parse(op, data[body:stop]))
        pos = stop


def _parse(op: int, body: bytes):
    try:
        return _PARSERS[op](ReadDataStream(BytesIO(body)))
    except Exception as exc:  # noqa: BLE001 - struct errors, end of data, bad UTF-8: damage
        raise Bad(f"a {Opcode(op).name.lower()} record does not parse ({type(exc).__name__})") from None


@dataclass
class _Summary:
    data_end: int
    """Where the data section ends: the DataEnd record's first byte (the summary's start if it is not there)."""
    data_crc: int = 0
    chunks: list[ChunkIndex] = field(default_factory=list)
    records: list = field(default_factory=list)


def _summary(f, size: int, damage: list[Damage]) -> _Summary | None:
    """Check the footer and the summary section (and find the DataEnd record) of a file that ends with the magic
    bytes; None where the footer itself is damaged."""
    footer_at = size - len(MAGIC) - _FOOTER.size
    if footer_at < len(MAGIC):
        damage.append(Damage("footer", "the file is too short for one", 0, size))
        return None
    f.seek(footer_at)
    footer = f.read(_FOOTER.size)
    op, n, summary_start, offsets_start, crc = _FOOTER.unpack(footer)
    start = summary_start or footer_at
    if op != Opcode.FOOTER or n != _FOOTER.size - 9 or not len(MAGIC) <= start <= footer_at:
        damage.append(Damage("footer", "not a valid footer record", footer_at, size))
        return None
    f.seek(start)
    summary = f.read(footer_at - start)
    out = _Summary(start)
    if crc and zlib.crc32(footer[:-4], zlib.crc32(summary)) != crc:
        damage.append(Damage("summary section", "CRC mismatch: its bytes changed after they were written",
                             start, size))
    else:
        try:
            _summary_records(summary, start, offsets_start or footer_at, out)
        except Bad as exc:
            damage.append(Damage("summary section", str(exc), start, size))
            out.chunks, out.records = [], []
    if start - _DATA_END.size >= len(MAGIC):
        f.seek(start - _DATA_END.size)
        op, n, data_crc = _DATA_END.unpack(f.read(_DATA_END.size))
        if op == Opcode.DATA_END and n == 4:
            out.data_end, out.data_crc = start - _DATA_END.size, data_crc
    return out


def _summary_records(summary: bytes, start: int, stop: int, out: _Summary) -> None:
    pos, end = 0, min(len(summary), stop - start)
    while pos < end:
        if pos + 9 > end:
            raise Bad("a record header is cut short")
        op, n = _RECORD.unpack_from(summary, pos)
        if pos + 9 + n > len(summary):
            raise Bad("a record runs past the footer")
        body = summary[pos + 9:pos + 9 + n]
        if op == Opcode.CHUNK_INDEX:
            try:
                out.chunks.append(ChunkIndex.read(ReadDataStream(BytesIO(body))))
            except Exception as exc:  # noqa: BLE001
                raise Bad(f"a chunk index record does not parse ({type(exc).__name__})") from None
        elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
            out.records.append(_parse(op, body))
        pos += 9 + n
    out.chunks.sort(key=lambda c: c.chunk_start_offset)


def walk(f, size: int) -> Walk:
    """Check and read the records of one MCAP file (``f`` open for binary reading, ``size`` bytes, magic bytes
    already checked). Raises :class:`UnsupportedCompression`; everything else that is wrong is in the result."""
    out = Walk()
    f.seek(max(0, size - len(MAGIC)))
    complete = size >= 2 * len(MAGIC) and f.read(len(MAGIC)) == MAGIC
    out.truncated = not complete
    summary = _summary(f, size, out.damage) if complete else None
    if summary is not None:
        out.summary_records = summary.records
    limit = summary.data_end if summary is not None else size
    chunks = summary.chunks if summary is not None else []
    index = {c.chunk_start_offset: i for i, c in enumerate(chunks)}
    of = f" of {len(chunks)}" if chunks else ""

    def chunk_damage(pos: int, reason: str, end: int, times=(None, None)) -> Damage:
        i = index.get(pos)
        if i is None:
            return Damage(f"chunk {count}{of}", reason, pos, end, *times)
        c = chunks[i]
        return Damage(f"chunk {i}{of}", reason, pos, end, c.message_start_time, c.message_end_time,
                      list(c.message_index_offsets))

    crc = zlib.crc32(MAGIC) if summary is not None and summary.data_crc else None
    seen: set[int] = set()
    pos, count, damaged_chunk = len(MAGIC), 0, None
    f.seek(pos)
    while pos < limit:
        head = f.read(9)
        n = _RECORD.unpack(head)[1] if len(head) == 9 else 0
        if len(head) < 9 or pos + 9 + n > limit:
            if not complete:
                break  # truncated: the writer stopped mid-record; read up to here
            nxt = next((c.chunk_start_offset for c in chunks if c.chunk_start_offset > pos), None)
            reason = f"a record length ({n}) runs past the data section: the record framing is damaged"
            out.damage.append(chunk_damage(pos, reason, nxt or limit) if pos in index or head[:1] == bytes([Opcode.CHUNK])
                              else Damage("records", reason, pos, nxt or limit))
            if nxt is None:
                break
            pos, crc, damaged_chunk = nxt, None, None
            f.seek(pos)
            continue
        op = head[0]
        content = f.read(n)
        if crc is not None:
            crc = zlib.crc32(content, zlib.crc32(head, crc))
        if op == Opcode.MESSAGE_INDEX and damaged_chunk is not None and len(content) >= 2:
            cid = struct.unpack_from("<H", content)[0]  # the channels of a damaged chunk, from the index after it
            if cid not in damaged_chunk.channel_ids:
                damaged_chunk.channel_ids.append(cid)
        elif op != Opcode.MESSAGE_INDEX:
            damaged_chunk = None
        if op == Opcode.CHUNK:
            count = index.get(pos, count)
            seen.add(pos)
            try:
                out.records.extend(chunk_records(content))
            except Bad as exc:
                damaged_chunk = chunk_damage(pos, str(exc), pos + 9 + n, chunk_times(content))
                out.damage.append(damaged_chunk)
            count += 1
        elif op == Opcode.MESSAGE:
            if n < _MESSAGE.size:
                out.damage.append(Damage("message record", "cut short", pos, pos + 9 + n))
            else:
                cid, seq, log_time, publish_time = _MESSAGE.unpack_from(content)
                out.records.append(Message(cid, log_time, content[_MESSAGE.size:], publish_time, seq))
        elif op in _PARSERS:
            try:
                out.records.append(_parse(op, content))
            except Bad as exc:
                out.damage.append(Damage(f"{Opcode(op).name.lower()} record", str(exc), pos, pos + 9 + n))
        elif op in (Opcode.DATA_END, Opcode.FOOTER):
            break
        pos += 9 + n
    for i, c in enumerate(chunks):
        if c.chunk_start_offset not in seen and not any(d.offset <= c.chunk_start_offset < d.end
                                                        for d in out.damage):
            out.damage.append(chunk_damage(c.chunk_start_offset, "not found where the summary's chunk index puts "
                                           "it", c.chunk_start_offset + c.chunk_length))
    if crc is not None and crc != summary.data_crc and not any(d.offset < limit for d in out.damage):
        out.damage.append(Damage("data section", "CRC mismatch: its bytes changed after they were written",
                                 0, summary.data_end))
    out.damage.sort(key=lambda d: d.offset)
    return out
