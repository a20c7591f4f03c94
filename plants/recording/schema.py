"""Channel layouts of a recording and their protobuf schemas.

A :class:`ChannelSpec` names a channel's topic, role and fields (with units and shapes). From it this module builds
a protobuf message type at run time (no generated code), whose ``FileDescriptorSet`` is embedded in the MCAP file,
so any MCAP tool decodes every field by name. Numeric fields map to ``double`` (float64) or ``float`` (float32);
fields with a shape map to packed ``repeated`` fields. String fields map to ``string``.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass, field
from functools import cached_property

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

ROLES = ("observation", "action", "state", "event", "log", "static", "reward")
"""What a channel holds: sensor readings, manipulated inputs, the true hidden state, ground-truth events,
human-readable log lines, data written once (geometry), or the task's reward signal (reward and discount of a
reinforcement-learning environment, one message per sample)."""

_PROTO_TYPE = {
    "float64": descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE,
    "float32": descriptor_pb2.FieldDescriptorProto.TYPE_FLOAT,
    "string": descriptor_pb2.FieldDescriptorProto.TYPE_STRING,
    "int64": descriptor_pb2.FieldDescriptorProto.TYPE_INT64,
}


@dataclass(frozen=True)
class FieldSpec:
    """One named field of a channel: a scalar (shape ()) or a fixed-shape array, with its unit."""

    name: str
    unit: str = ""
    shape: tuple[int, ...] = ()
    dtype: str = "float64"
    doc: str = ""

    def __post_init__(self) -> None:
        if self.dtype not in _PROTO_TYPE:
            raise ValueError(f"field {self.name}: dtype must be one of {sorted(_PROTO_TYPE)}")
        if self.dtype in ("string", "int64") and self.shape:
            raise ValueError(f"field {self.name}: {self.dtype} fields must be scalars")

    @property
    def size(self) -> int:
        n = 1
        for s in self.shape:
            n *= s
        return n


@dataclass(frozen=True)
class ChannelSpec:
    """A channel: MCAP topic, protobuf message name (package.Message), role and fields in wire order."""

    topic: str
    message: str
    role: str
    fields: tuple[FieldSpec, ...]
    doc: str = ""
    extra: tuple[tuple[str, str], ...] = field(default=())
    """Further channel metadata (key, JSON value), e.g. the wavelengths of a spectrum."""

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"channel {self.topic}: role must be one of {ROLES}")
        if "." not in self.message:
            raise ValueError(f"channel {self.topic}: message name needs a package, e.g. 'cstr.Sensors'")

    def __getstate__(self) -> dict:
        """Pickled (the decode cache) without the cached message class, a class built at run time that pickle
        cannot store; it is rebuilt from the fields when first used."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @property
    def numeric(self) -> bool:
        return all(f.dtype in ("float64", "float32") for f in self.fields)

    def metadata(self) -> dict[str, str]:
        """MCAP channel metadata: role, fields with units and shapes, doc, extras (all strings)."""
        meta = {
            "role": self.role,
            "fields": json.dumps([{**asdict(f), "shape": list(f.shape)} for f in self.fields]),
            "doc": self.doc,
        }
        meta.update(dict(self.extra))
        return meta

    @classmethod
    def from_metadata(cls, topic: str, message: str, meta: dict[str, str]) -> "ChannelSpec | None":
        """Inverse of :meth:`metadata`; None for a channel written by another tool (no field list)."""
        if "fields" not in meta or meta.get("role") not in ROLES:
            return None
        try:
            fields = tuple(FieldSpec(f["name"], f.get("unit", ""), tuple(f.get("shape", ())), f.get("dtype", "float64"),
                                     f.get("doc", "")) for f in json.loads(meta["fields"]))
        except (ValueError, KeyError, TypeError):
            return None
        extra = tuple((k, v) for k, v in meta.items() if k not in ("role", "fields", "doc"))
        return cls(topic, message, meta["role"], fields, meta.get("doc", ""), extra)

    def extra_value(self, key: str, default=None):
        for k, v in self.extra:
            if k == key:
                return json.loads(v)
        return default

    @cached_property
    def file_descriptor(self) -> descriptor_pb2.FileDescriptorProto:
        package, _, name = self.message.rpartition(".")
        fdp = descriptor_pb2.FileDescriptorProto(name=f"{self.message}.proto", package=package, syntax="proto3")
        msg = fdp.message_type.add(name=name)
        for number, f in enumerate(self.fields, start=1):
            label = (descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED if f.shape
                     else descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL)
            msg.field.add(name=f.name, number=number, type=_PROTO_TYPE[f.dtype], label=label, json_name=f.name)
        return fdp

    @cached_property
    def schema_data(self) -> bytes:
        """Serialized FileDescriptorSet: the MCAP schema record's data for encoding 'protobuf'."""
        return descriptor_pb2.FileDescriptorSet(file=[self.file_descriptor]).SerializeToString()

    @cached_property
    def message_class(self):
        pool = descriptor_pool.DescriptorPool()
        pool.Add(self.file_descriptor)
        return message_factory.GetMessageClass(pool.FindMessageTypeByName(self.message))


def message_class_from_schema(name: str, data: bytes):
    """Protobuf message class for an MCAP schema record (encoding 'protobuf', data = FileDescriptorSet)."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(data)
    pool = descriptor_pool.DescriptorPool()
    pending = list(fds.file)
    # add files after their dependencies
    while pending:
        progressed = False
        for fdp in list(pending):
            try:
                pool.Add(fdp)
            except TypeError:
                continue
            pending.remove(fdp)
            progressed = True
        if not progressed:
            for fdp in pending:
                pool.Add(fdp)
            break
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
