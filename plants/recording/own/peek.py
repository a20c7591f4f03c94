"""What a recording says about itself without decoding a message: its metadata record, whether it was finished,
and how many messages its fullest channel holds. Reads the first records and the summary at the end (a few KB),
for checking many files quickly (``simulate --resume``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mcap.reader import SeekingReader
from mcap.records import Header, Metadata
from mcap.stream_reader import StreamReader

from ..base import MAGIC, METADATA_NAME, RecordingError, check_magic, decode_metadata


@dataclass
class Peek:
    metadata: dict
    """The ``worldmodel`` metadata record, JSON-decoded."""
    finished: bool
    """The file ends with the MCAP footer and magic (its writer closed it)."""
    most_messages: int | None
    """Messages on the channel that has the most, from the summary's statistics; None without them."""


def peek(path: str | os.PathLike) -> Peek:
    """The metadata record, end and message count of the recording at ``path``; RecordingError when it has no
    readable ``worldmodel`` metadata record."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        check_magic(path, f.read(len(MAGIC)))
        f.seek(max(0, size - len(MAGIC)))
        finished = size >= 2 * len(MAGIC) and f.read(len(MAGIC)) == MAGIC
        f.seek(0)
        raw = None
        try:
            for record in StreamReader(f, emit_chunks=True).records:  # this project writes it right after the header
                if isinstance(record, Metadata) and record.name == METADATA_NAME:
                    raw = dict(record.metadata)
                    break
                if not isinstance(record, (Header, Metadata)):  # a chunk, a schema, ...: it is not first
                    break
        except Exception:  # noqa: BLE001 - damage: try the summary
            pass
        most = None
        if finished:
            try:
                f.seek(0)
                reader = SeekingReader(f)
                if raw is None:
                    raw = next((dict(m.metadata) for m in reader.iter_metadata() if m.name == METADATA_NAME), None)
                summary = reader.get_summary()
                if summary is not None and summary.statistics is not None:
                    most = max(summary.statistics.channel_message_counts.values(), default=0)
            except Exception:  # noqa: BLE001 - a damaged end: no summary
                pass
    if raw is None:
        raise RecordingError(f"{path}: no readable '{METADATA_NAME}' metadata record")
    return Peek(decode_metadata(raw), finished, most)


def has_metadata_record(path) -> bool:
    """Whether the MCAP file at ``path`` carries this project's ``worldmodel`` metadata record (then it is read
    as a recording of this format, else through field paths). RecordingError for a file that is not MCAP."""
    check_magic(path)
    try:
        peek(path)
    except RecordingError:
        return False
    return True
