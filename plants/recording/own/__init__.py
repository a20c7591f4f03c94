"""This project's own recording format: one run per MCAP file, protobuf-encoded, schemas embedded, with its
``worldmodel`` metadata record (docs/recording-format.md). It never imports the foreign wing.

- ``writer``: one run to one MCAP file, atomically
- ``reader``: one file read into columns
- ``follow``: reading a file still being written
- ``peek``: a file's metadata record and message count, without decoding its messages
- ``foxglove``: Foxglove's well-known schemas, column-wise
"""
