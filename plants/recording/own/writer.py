"""Write one run to one MCAP file, atomically.

The file is written under a temporary name in the target folder and renamed when complete, so an interrupted
simulation leaves either a whole recording or nothing (a stray ``*.tmp-*`` file at worst, which readers ignore).
"""

from __future__ import annotations

import json
import os
import sys
from contextlib import ExitStack
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from plants.files import replacing

from .. import codec
from ..base import METADATA_NAME
from ..schema import ChannelSpec

FORMAT_VERSION = "2.1"
"""Version of the recording layout (docs/recording-format.md). Readers accept the same major version."""
CHUNK_BYTES = 64 * 1024
"""Chunk size: small enough that a truncated file loses little, large enough to compress well."""


def _descriptor_set(file_descriptor) -> bytes:
    """FileDescriptorSet bytes of a compiled protobuf file and all its dependencies (dependencies first)."""
    from google.protobuf import descriptor_pb2

    seen, files = set(), []

    def visit(fd):
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            visit(dep)
        proto = descriptor_pb2.FileDescriptorProto()
        fd.CopyToProto(proto)
        files.append(proto)

    visit(file_descriptor)
    return descriptor_pb2.FileDescriptorSet(file=files).SerializeToString()


class RecordingWriter:
    """Context manager writing one recording. Use ``channel`` to declare channels, then ``write_columns``.

    metadata: the run's description; every value is stored as JSON text (strings too, so "1.0" stays a string).
    ``format_version`` is added. overwrite False: the finished file never replaces a file at ``path``, not even one
    that appeared while it was written (FileExistsError; ``plants.files.publish``).
    """

    def __init__(self, path: str | os.PathLike, metadata: dict, library: str = "worldmodel", overwrite: bool = True):
        self.path = Path(path)
        self.overwrite = overwrite
        self.metadata = {k: json.dumps(v, sort_keys=True)
                         for k, v in {"format_version": FORMAT_VERSION, **metadata}.items()}
        self.library = library
        self._file = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}

    def __enter__(self) -> "RecordingWriter":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with ExitStack() as files:  # on exit: close the file, then rename it into place (clean exit) or remove it
            tmp = files.enter_context(replacing(self.path, clobber=self.overwrite))
            self._file = files.enter_context(open(tmp, "wb"))
            self._writer = Writer(self._file, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD,
                                  enable_data_crcs=True)  # also covers the metadata record outside chunks
            self._writer.start(profile="", library=self.library)
            self._writer.add_metadata(METADATA_NAME, self.metadata)
            self._files = files.pop_all()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        # renamed only once finished and on disk: not when Ctrl-C lands inside finish or fsync. Closing the file
        # flushes what is left in its buffer, which on a full disk fails too, naming no file
        try:
            if exc_type is None:
                try:
                    self._writer.finish()
                    self._file.flush()
                    os.fsync(self._file.fileno())
                except BaseException:
                    self._files.__exit__(*sys.exc_info())
                    raise
            self._files.__exit__(exc_type, exc, tb)
        except OSError as error:
            if error.errno is None:  # not a failed write: FileExistsError from publishing the file, as it is
                raise
            raise self._named(error) from None
        if isinstance(exc, OSError) and exc.filename is None:
            raise self._named(exc) from None

    def _named(self, error: OSError) -> OSError:
        """A write error that names no file (a full disk inside the MCAP writer's buffered writes) names this
        recording: ``No space left on device: PATH``."""
        return error if error.filename is not None else OSError(error.errno, error.strerror, str(self.path))

    def channel(self, spec: ChannelSpec) -> int:
        """Register a channel (and its schema) once; returns its id."""
        if spec.topic not in self._channels:
            schema_id = self._writer.register_schema(spec.message, "protobuf", spec.schema_data)
            self._channels[spec.topic] = self._writer.register_channel(spec.topic, "protobuf", schema_id,
                                                                       spec.metadata())
        return self._channels[spec.topic]

    def foreign_channel(self, topic: str, message_class, role: str, doc: str = "") -> int:
        """Register a channel with a compiled protobuf type (e.g. a Foxglove schema)."""
        if topic not in self._channels:
            desc = message_class.DESCRIPTOR
            schema_id = self._writer.register_schema(desc.full_name, "protobuf", _descriptor_set(desc.file))
            self._channels[topic] = self._writer.register_channel(topic, "protobuf", schema_id,
                                                                  {"role": role, "doc": doc})
        return self._channels[topic]

    def _add(self, channel_id: int, t_ns: int, data: bytes) -> None:
        seq = self._sequence.get(channel_id, 0)
        self._writer.add_message(channel_id, t_ns, data, t_ns, seq)
        self._sequence[channel_id] = seq + 1

    def write_columns(self, spec: ChannelSpec, t_ns: np.ndarray, columns: dict[str, np.ndarray]) -> None:
        """Write n messages: t_ns (n,) log times in ns, columns[field] (n, *shape)."""
        cid = self.channel(spec)
        encoded = codec.encode(spec, columns)
        size = encoded.shape[1]
        blob = encoded.tobytes()
        for i, t in enumerate(np.asarray(t_ns, dtype=np.int64).tolist()):
            self._add(cid, t, blob[i * size:(i + 1) * size])

    def write_encoded(self, topic: str, t_ns, datas: list[bytes]) -> None:
        """Write already-serialized messages (e.g. from :mod:`plants.recording.foxglove`) at times t_ns (n,)."""
        cid = self._channels[topic]
        for t, data in zip(np.asarray(t_ns, dtype=np.int64).tolist(), datas):
            self._add(cid, t, data)

    def flush(self) -> None:
        """End the chunk in progress and hand everything written so far to the OS (no fsync): a reader following
        the growing file (``follow.Follower``) then sees every message up to here. A live recorder calls it once
        per sample; each call costs a chunk record and its index (compression works per chunk)."""
        self._writer.flush()

    def write_message(self, topic_or_spec, t_ns: int, message) -> None:
        """Write one protobuf message (an instance of the channel's message class) at t_ns."""
        topic = topic_or_spec.topic if isinstance(topic_or_spec, ChannelSpec) else topic_or_spec
        if isinstance(topic_or_spec, ChannelSpec):
            self.channel(topic_or_spec)
        self._add(self._channels[topic], int(t_ns), message.SerializeToString())
