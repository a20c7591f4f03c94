"""The recording format: one run per MCAP file, protobuf-encoded, schemas embedded (docs/recording-format.md).

This package is the only code that knows the MCAP byte layout. Writers use :class:`RecordingWriter` with
:class:`ChannelSpec` channel layouts; readers use :func:`read` / :func:`read_many`.
"""

from . import foxglove
from .columns import Column, Columns
from .reader import Channel, Recording, RecordingError, cache_dir, find, read, read_many
from .schema import ROLES, ChannelSpec, FieldSpec
from .writer import FORMAT_VERSION, METADATA_NAME, RecordingWriter

__all__ = ["foxglove", "Channel", "Column", "Columns", "ChannelSpec", "FieldSpec", "FORMAT_VERSION", "METADATA_NAME", "Recording", "RecordingError",
           "RecordingWriter", "ROLES", "cache_dir", "find", "read", "read_many"]
