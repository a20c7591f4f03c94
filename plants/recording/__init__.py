"""The recordings: one run per MCAP file, protobuf-encoded, schemas embedded (docs/recording-format.md), and other
programs' MCAP files read by field path.

This package is the only code that knows the MCAP byte layout. Writers use :class:`RecordingWriter` with
:class:`ChannelSpec` channel layouts; readers use :func:`read` / :func:`read_many`.

At the bottom, what both wings share (no module here imports a wing):

- ``base``: RecordingError, the MCAP magic bytes, this format's metadata record
- ``integrity``: checked reading of MCAP bytes, the record walker (chunk, summary and data CRCs), damaged spans
  located
- ``schema``: channel layouts and protobuf schemas
- ``codec``: columnar protobuf encoding and decoding
- ``columns``: the column and sample-clock value objects (Column, Columns)
- ``run``: one decoded run (Recording, Channel)

The two wings, the own never importing the foreign:

- ``own``: this format: writer, reader, follow, peek, foxglove
- ``foreign``: other writers' files by field path: topics, fieldtree, cdr, protofields, jsonfields, mcapscan,
  resample, follow

At the top:

- ``load``: read_many over files and folders of either wing, with the decoded-column cache
"""

from .columns import Column, Columns
from .base import METADATA_NAME, RecordingError
from .foreign import Decoded, FieldPathError, NumericField, TopicInfo, decode, list_topics, split_field_path
from .load import cache_dir, find, read_many
from .own import foxglove
from .own.reader import read
from .own.writer import FORMAT_VERSION, RecordingWriter
from .run import Channel, Recording
from .schema import ROLES, ChannelSpec, FieldSpec

__all__ = ["foxglove", "Channel", "Column", "Columns", "ChannelSpec", "Decoded", "FieldPathError", "FieldSpec",
           "FORMAT_VERSION", "METADATA_NAME", "NumericField", "Recording", "RecordingError", "RecordingWriter", "ROLES",
           "TopicInfo", "cache_dir", "decode", "find", "list_topics", "read", "read_many", "split_field_path"]
