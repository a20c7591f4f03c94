"""The recording format: one run per MCAP file, protobuf-encoded, schemas embedded (docs/recording-format.md).

This package is the only code that knows the MCAP byte layout. Writers use :class:`RecordingWriter` with
:class:`ChannelSpec` channel layouts; readers use :func:`read` / :func:`read_many`.

- ``schema``: channel layouts and protobuf schemas
- ``codec``: columnar protobuf encoding and decoding
- ``foxglove``: Foxglove's well-known schemas, column-wise
- ``columns``: the column and sample-clock value objects (Column, Columns)
- ``writer``: one run to one MCAP file, atomically
- ``reader``: read, read_many, the decoded-column cache
- ``integrity``: checked reading of MCAP bytes (chunk, summary and data CRCs), damaged spans located
- ``follow``: reading a file still being written
- ``peek``: a file's metadata record and message count, without decoding its messages
- ``foreign``: other writers' MCAP files (ROS 2 bags, protobuf and JSON logs) by topic and field path, with
  ``fieldtree`` (field paths against a schema), ``cdr``, ``protofields``, ``jsonfields`` (one per encoding) and
  ``mcapscan`` (their records, checked, or from the summary and message indexes)
"""

from . import foxglove
from .columns import Column, Columns
from .foreign import Decoded, FieldPathError, NumericField, TopicInfo, decode, list_topics, split_field_path
from .reader import Channel, Recording, RecordingError, cache_dir, find, read, read_many
from .schema import ROLES, ChannelSpec, FieldSpec
from .writer import FORMAT_VERSION, METADATA_NAME, RecordingWriter

__all__ = ["foxglove", "Channel", "Column", "Columns", "ChannelSpec", "Decoded", "FieldPathError", "FieldSpec",
           "FORMAT_VERSION", "METADATA_NAME", "NumericField", "Recording", "RecordingError", "RecordingWriter", "ROLES",
           "TopicInfo", "cache_dir", "decode", "find", "list_topics", "read", "read_many", "split_field_path"]
