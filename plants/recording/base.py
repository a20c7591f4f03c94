"""What both wings of the recording package share, at its bottom: the one error a reader raises, the MCAP magic
bytes, and this project's metadata record (its name and the decoding of its values)."""

from __future__ import annotations

import json
import os

from .integrity import MAGIC

METADATA_NAME = "worldmodel"
"""The name of the metadata record that makes an MCAP file a recording of this format (docs/recording-format.md)."""


class RecordingError(Exception):
    """A recording cannot be used; the message is one line meant for the user."""


def check_magic(path: str | os.PathLike, head: bytes | None = None) -> None:
    """Raise RecordingError unless the file starts with the MCAP magic bytes. head: its first bytes where they are
    read already (at least ``len(MAGIC)`` of them), else they are read from ``path``."""
    if head is None:
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
    if head[:len(MAGIC)] != MAGIC:
        raise RecordingError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")


def decode_metadata(data: dict[str, str]) -> dict:
    """The ``worldmodel`` metadata record's values, JSON-decoded where they are JSON (else the string as stored)."""
    out = {}
    for k, v in data.items():
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out


def unsupported_compression(path: str | os.PathLike, compression: Exception) -> RecordingError:
    """The error for a file whose chunks use a compression this installation cannot decompress
    (:class:`.integrity.UnsupportedCompression`, whose text names it)."""
    return RecordingError(f"{path}: its chunks use {compression} compression, which this installation cannot "
                          f"decompress")
