"""Follow a recording while it is being written: read what is complete, come back later for the rest.

A :class:`Follower` keeps a file offset. Each :meth:`Follower.poll` reads the bytes that arrived since the last
one, parses every complete MCAP record (top-level records and the records inside complete chunks), and returns
the new samples per channel as columns. A record that is not complete yet (a file that ends mid-record, because
the writer is still at work or stopped) stays pending until its remaining bytes arrive. Every chunk's CRC is
checked: a damaged chunk raises RecordingError, or, with ``damaged="skip"``, is left out and reported in the
update's ``problems`` while the chunks after it are read. The footer ends the stream. A writer that works under
a temporary name (``run-NNNNN.mcap.tmp-PID``, see :mod:`.writer`) is followed through that file when the final
name does not exist yet; the rename at its end does not disturb the reading.
The monitor aligns the channels' samples into time steps (``worldmodel.monitoring.align``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel as McapChannel
from mcap.records import Message, Metadata, Schema

from .. import codec, integrity
from ..base import MAGIC, METADATA_NAME, RecordingError, check_magic, decode_metadata, unsupported_compression
from ..schema import ChannelSpec, message_class_from_schema
from .reader import DAMAGED, check_version

READ_BLOCK = 16 * 1024 * 1024
"""Most bytes read per poll, so that following a large finished file keeps its memory bounded."""
RECORD_LIMIT = 1 << 31
"""A record length above this is damage, not data (the writer's chunks are 64 KiB)."""


@dataclass
class Update:
    """What one poll found. ``samples[topic] = (t_ns (n,) int64, {field: (n, *shape)})`` for numeric channels."""

    metadata: dict | None = None
    """The recording's ``worldmodel`` metadata record, in the update that first reads it."""
    channels: dict[str, ChannelSpec] = field(default_factory=dict)
    """Channels first declared in this update."""
    samples: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]] = field(default_factory=dict)
    events: list[dict] = field(default_factory=list)
    """Messages of event channels: {"topic", "t_s", and the event's fields (kind, name, magnitude, ...)}."""
    problems: list[str] = field(default_factory=list)
    """Damage found in this update (one line each), with ``damaged="skip"``: a damaged chunk is left out and the
    stream goes on; damage to the record framing (or payloads that do not decode) ends it."""
    finished: bool = False
    """The footer was read (or damage ended the stream): nothing more will come."""
    new_bytes: int = 0

    @property
    def empty(self) -> bool:
        return not (self.metadata or self.channels or self.samples or self.events or self.problems)


class Follower:
    """Incremental reader of one recording that may still be growing. Not thread-safe; one reader per file.

    damaged: ``"error"``: damage raises RecordingError from :meth:`poll`; ``"skip"``: it is reported in the
    update's ``problems`` (a damaged chunk is left out and the stream goes on, other damage ends it)."""

    def __init__(self, path: str | os.PathLike, damaged: str = "error"):
        if damaged not in DAMAGED:
            raise ValueError(f"damaged must be one of {', '.join(DAMAGED)}, not {damaged!r}")
        self.path = Path(path)
        self.damaged = damaged
        self._chunks = 0
        self._orphans: dict[int, list[Message]] | None = None
        self._foreign: set[int] = set()
        self.file: Path | None = None
        """The file actually read: ``path``, or the writer's temporary file while ``path`` does not exist."""
        self._fd: int | None = None
        self._offset = 0
        self._buf = b""
        self._magic_ok = False
        self._schemas: dict[int, Schema] = {}
        self._specs: dict[int, ChannelSpec] = {}
        self._event_classes: dict[int, object] = {}
        self.metadata: dict | None = None
        self.channels: dict[str, ChannelSpec] = {}
        self.finished = False
        self.messages = 0

    @property
    def incomplete_bytes(self) -> int:
        """Bytes at the end of what was read that do not yet make a complete record."""
        return len(self._buf)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "Follower":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _open(self) -> bool:
        candidates = [self.path] if self.path.is_file() else \
            sorted(self.path.parent.glob(f"{self.path.name}.tmp-*"), key=lambda p: p.stat().st_mtime)
        for p in reversed(candidates):
            try:
                self._fd = os.open(p, os.O_RDONLY)
            except FileNotFoundError:  # renamed between the listing and the open: try again next poll
                continue
            self.file = p
            return True
        return False

    def poll(self) -> Update:
        """Read what arrived since the last poll. Raises RecordingError when the file is not an MCAP recording."""
        up = Update(finished=self.finished)
        if self.finished or (self._fd is None and not self._open()):
            return up
        size = os.fstat(self._fd).st_size
        if size > self._offset:
            data = os.pread(self._fd, min(size - self._offset, READ_BLOCK), self._offset)
            self._offset += len(data)
            up.new_bytes = len(data)
            self._buf += data
        if not self._magic_ok:
            if len(self._buf) < len(MAGIC):
                return up
            check_magic(self.file, self._buf)
            self._buf, self._magic_ok = self._buf[len(MAGIC):], True
        pending: dict[int, list[Message]] = {}
        pos, buf = 0, self._buf
        while len(buf) - pos >= 9 and not self.finished:
            opcode = buf[pos]
            length = int.from_bytes(buf[pos + 1:pos + 9], "little")
            if length > RECORD_LIMIT:
                self._damage(up, f"{self.file}: damaged record at byte {self._offset - len(buf) + pos} "
                                 f"(length {length}); stopped reading there")
                break
            end = pos + 9 + length
            if end > len(buf):
                break  # the rest of this record has not arrived yet
            try:
                self._record(opcode, buf[pos + 9:end], length, pending, up, self._offset - len(buf) + pos)
            except RecordingError:
                raise
            except integrity.UnsupportedCompression as exc:
                raise unsupported_compression(self.file, exc) from None
            except Exception as exc:  # noqa: BLE001 - damaged bytes of any kind end the stream, data so far kept
                self._damage(up, f"{self.file}: damaged record at byte {self._offset - len(buf) + pos} "
                                 f"({type(exc).__name__}); stopped reading there")
                break
            pos = end
        self._buf = buf[pos:] if not self.finished else b""
        self._decode(pending, up)
        up.finished = self.finished
        return up

    def _damage(self, up: Update, line: str, ends: bool = True) -> None:
        """Damage: raised (``damaged="error"``) or reported; ``ends``: nothing after it can be read."""
        if self.damaged == "error":
            raise RecordingError(line)
        up.problems.append(line)
        self.finished = self.finished or ends

    def _record(self, opcode: int, content: bytes, length: int, pending: dict, up: Update, offset: int) -> None:
        stream = ReadDataStream(BytesIO(content))
        if opcode == Opcode.CHUNK:
            index, self._chunks = self._chunks, self._chunks + 1
            try:
                records = integrity.chunk_records(content)
            except integrity.Bad as exc:
                where = integrity.Damage(f"chunk {index}", str(exc), offset, offset + 9 + length,
                                         *integrity.chunk_times(content)).describe()
                if self.damaged == "error":
                    raise RecordingError(f"{self.file}: damaged {where}; re-record the run or leave the file out")
                self._damage(up, f"{self.file}: damaged {where}; left out", ends=False)
                if self._orphans is None:  # from now on, messages of channels not declared yet wait for the
                    self._orphans = {}  # summary's copies of the channel records (lost with the damaged chunk)
                return
            for r in records:
                self._inner(r, pending, up)
        elif opcode == Opcode.MESSAGE:
            self._inner(Message.read(stream, length), pending, up)
        elif opcode == Opcode.SCHEMA:
            self._inner(Schema.read(stream), pending, up)
        elif opcode == Opcode.CHANNEL:
            self._inner(McapChannel.read(stream), pending, up)
        elif opcode == Opcode.METADATA:
            record = Metadata.read(stream)
            if record.name == METADATA_NAME:
                self.metadata = decode_metadata(dict(record.metadata))
                check_version(self.file, self.metadata)
                up.metadata = self.metadata
        elif opcode == Opcode.FOOTER:
            self.finished = True
        # header, indexes, statistics, summary offsets, attachments: nothing to follow

    def _inner(self, record, pending: dict, up: Update) -> None:
        if isinstance(record, Message):
            if record.channel_id in self._specs or record.channel_id in self._event_classes:
                pending.setdefault(record.channel_id, []).append(record)
                self.messages += 1
            elif self._orphans is not None and record.channel_id not in self._foreign:
                self._orphans.setdefault(record.channel_id, []).append(record)
        elif isinstance(record, Schema):
            self._schemas[record.id] = record
        elif isinstance(record, McapChannel):
            schema = self._schemas.get(record.schema_id)
            try:
                spec = ChannelSpec.from_metadata(record.topic, schema.name if schema else "", dict(record.metadata),
                                                 schema.data if schema else None)
            except ValueError as exc:  # a field list this reader cannot decode: one line, like read()
                self._damage(up, f"{self.file}: {exc}")
                return
            if spec is None or schema is None:
                self._foreign.add(record.id)
                return  # a channel of another tool (e.g. the Foxglove log): not followed
            if spec.role == "event" or not spec.numeric:
                self._event_classes[record.id] = (spec, message_class_from_schema(spec.message, schema.data))
            else:
                self._specs[record.id] = spec
            self.channels[spec.topic] = up.channels[spec.topic] = spec
            for m in (self._orphans or {}).pop(record.id, []):  # declared in a damaged chunk, again in the summary
                self._inner(m, pending, up)

    def _decode(self, pending: dict[int, list[Message]], up: Update) -> None:
        for cid, msgs in pending.items():
            if cid in self._event_classes:
                spec, cls = self._event_classes[cid]
                for m in msgs:
                    msg = cls.FromString(m.data)
                    up.events.append({"topic": spec.topic, "t_s": m.log_time / 1e9,
                                      **{f.name: getattr(msg, f.name) for f in spec.fields}})
                continue
            spec = self._specs[cid]
            t_ns = np.fromiter((m.log_time for m in msgs), dtype=np.int64, count=len(msgs))
            try:
                up.samples[spec.topic] = (t_ns, codec.decode(spec, [m.data for m in msgs]))
            except Exception as exc:  # noqa: BLE001 - foreign or damaged payloads
                self._damage(up, f"{self.file}: channel {spec.topic} does not decode as {spec.message}: {exc}")
        up.events.sort(key=lambda e: e["t_s"])
