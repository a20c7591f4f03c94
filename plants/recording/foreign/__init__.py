"""Other writers' MCAP files (ROS 2 bags, protobuf and JSON logs), read by topic and field path and aligned to one
sample clock into the recordings the own wing gives (:mod:`..run`). It reads through the bottom modules and the
own wing's follower; nothing below it imports it.

- ``topics``: what a file holds, and the chosen field paths decoded into columns (``list_topics``, ``decode``)
- ``fieldtree``: field paths against a schema's tree of fields, which one module per encoding builds:
- ``cdr``: ROS 2 messages (``ros2msg``, ``ros2idl`` schemas; CDR)
- ``protofields``: protobuf messages (a FileDescriptorSet schema)
- ``jsonfields``: JSON messages (``jsonschema``)
- ``mcapscan``: their records, checked, or from the summary and message indexes
- ``resample``: topics at their own rates aligned to one clock, split into segments at gaps
- ``follow``: a foreign file followed and aligned as it grows
"""

from .topics import (Decoded, FieldPathError, NumericField, Survey, TopicDecoder, TopicInfo, decode, list_topics,
                     split_field_path, survey)

__all__ = ["Decoded", "FieldPathError", "NumericField", "Survey", "TopicInfo", "decode", "list_topics",
           "TopicDecoder", "split_field_path", "survey"]
