"""Channel layouts of a recording and their protobuf schemas.

A :class:`ChannelSpec` names a channel's topic, role and fields (with units and shapes). From it this module builds
a protobuf message type at run time (no generated code), whose ``FileDescriptorSet`` is embedded in the MCAP file,
so any MCAP tool decodes every field by name. Numeric fields map to ``double`` (float64) or ``float`` (float32);
fields with a shape map to packed ``repeated`` fields. String fields map to ``string``.

A spec our writers build numbers its fields 1, 2, ... in order. A spec read from a file
(:meth:`ChannelSpec.from_metadata` with the schema record's data) carries that file's schema, and its fields'
numbers and types are the schema's: the decoder reads what the file says, whoever wrote it.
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

_T = descriptor_pb2.FieldDescriptorProto
_PROTO_TYPE = {
    "float64": descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE,
    "float32": descriptor_pb2.FieldDescriptorProto.TYPE_FLOAT,
    "string": descriptor_pb2.FieldDescriptorProto.TYPE_STRING,
    "int64": descriptor_pb2.FieldDescriptorProto.TYPE_INT64,
}
_DTYPE_OF = {_T.TYPE_DOUBLE: "float64", _T.TYPE_FLOAT: "float32", _T.TYPE_STRING: "string", _T.TYPE_INT64: "int64",
             _T.TYPE_INT32: "int64", _T.TYPE_UINT32: "int64", _T.TYPE_SINT32: "int64", _T.TYPE_SINT64: "int64"}
"""Protobuf field type -> the dtype a reader decodes it as (integers as int64)."""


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
    """A channel: MCAP topic, protobuf message name (package.Message), role and fields in wire order.

    schema: the schema record's data (a serialized ``FileDescriptorSet``) of a spec read from a file; the fields'
    protobuf numbers and the message class then come from it. Empty for a spec our writers build: fields are
    numbered 1, 2, ... in order, and the message name needs a package."""

    topic: str
    message: str
    role: str
    fields: tuple[FieldSpec, ...]
    doc: str = ""
    extra: tuple[tuple[str, str], ...] = field(default=())
    """Further channel metadata (key, JSON value), e.g. the wavelengths of a spectrum."""
    schema: bytes = field(default=b"", compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"channel {self.topic}: role must be one of {ROLES}")
        if "." not in self.message and not self.schema:
            raise ValueError(f"channel {self.topic}: message name needs a package, e.g. 'cstr.Sensors'")

    def __getstate__(self) -> dict:
        """Pickled (the decode cache) without the cached message class, a class built at run time that pickle
        cannot store; it is rebuilt (from the schema, or the fields) when first used."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @property
    def numeric(self) -> bool:
        return all(f.dtype in ("float64", "float32") for f in self.fields)

    @cached_property
    def numbers(self) -> tuple[int, ...]:
        """Each field's protobuf field number: the schema's, else 1, 2, ... in order."""
        if not self.schema:
            return tuple(range(1, len(self.fields) + 1))
        by_name = self.message_class.DESCRIPTOR.fields_by_name
        return tuple(by_name[f.name].number for f in self.fields)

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
    def from_metadata(cls, topic: str, message: str, meta: dict[str, str],
                      schema: bytes | None = None) -> "ChannelSpec | None":
        """Inverse of :meth:`metadata`; None for a channel without a ``fields`` list (another tool's, e.g. a
        Foxglove log). ``role`` and ``doc`` are plain text, or a JSON string (``"observation"`` with its quotes).

        schema: the channel's schema record data (``FileDescriptorSet``): every listed field must be in it, and
        its number and type are the schema's (``dtype`` in the list may be left out; given, it must agree).
        Raises ValueError, one line naming the channel, for an unknown role, a malformed field list, or a schema
        that does not match the list."""
        if "fields" not in meta:
            return None
        role = _text(meta.get("role", ""))
        if role not in ROLES:
            given = f"role {meta['role']!r}" if "role" in meta else "no role"
            raise ValueError(f"channel {topic}: {given}; the role is one of {', '.join(ROLES)}, as plain text")
        listed, message_class = _field_list(topic, meta["fields"]), None
        if schema:
            listed, message_class = _schema_types(topic, message, schema, listed)
        try:
            fields = tuple(FieldSpec(f["name"], f["unit"], f["shape"], f["dtype"] or "float64", f["doc"])
                           for f in listed)
        except ValueError as exc:
            raise ValueError(f"channel {topic}: {exc}") from None
        extra = tuple((k, v) for k, v in meta.items() if k not in ("role", "fields", "doc"))
        spec = cls(topic, message, role, fields, _text(meta.get("doc", "")), extra, schema or b"")
        if message_class is not None:
            spec.__dict__["message_class"] = message_class  # the cached_property, built once
        return spec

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
        for number, f in zip(self.numbers, self.fields):
            label = (descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED if f.shape
                     else descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL)
            msg.field.add(name=f.name, number=number, type=_PROTO_TYPE[f.dtype], label=label, json_name=f.name)
        return fdp

    @cached_property
    def schema_data(self) -> bytes:
        """Serialized FileDescriptorSet: the MCAP schema record's data for encoding 'protobuf' (the file's own,
        for a spec read from a file)."""
        return self.schema or descriptor_pb2.FileDescriptorSet(file=[self.file_descriptor]).SerializeToString()

    @cached_property
    def message_class(self):
        if self.schema:
            return message_class_from_schema(self.message, self.schema)
        pool = descriptor_pool.DescriptorPool()
        pool.Add(self.file_descriptor)
        return message_factory.GetMessageClass(pool.FindMessageTypeByName(self.message))


def _text(value: str) -> str:
    """A channel's ``role`` or ``doc``: plain text, or a JSON string literal (quotes included), decoded."""
    if value.startswith('"'):
        try:
            decoded = json.loads(value)
        except ValueError:
            return value
        if isinstance(decoded, str):
            return decoded
    return value


def _field_list(topic: str, text: str) -> list[dict]:
    """The ``fields`` metadata as dicts name, unit, shape (a tuple), dtype (None where not given), doc."""
    form = "a JSON list of objects {name, unit, shape, dtype, doc}, only name required"
    try:
        items = json.loads(text)
        if isinstance(items, str):  # JSON text encoded once more
            items = json.loads(items)
    except ValueError:
        raise ValueError(f"channel {topic}: 'fields' is not JSON; it must be {form}") from None
    if not isinstance(items, list) or not items or not all(isinstance(f, dict) and isinstance(f.get("name"), str)
                                                           for f in items):
        raise ValueError(f"channel {topic}: 'fields' must be {form}")
    out = []
    for f in items:
        shape = f.get("shape") or ()
        shape = (shape,) if isinstance(shape, int) else shape
        if not isinstance(shape, (list, tuple)) or not all(isinstance(n, int) and n > 0 for n in shape):
            raise ValueError(f"channel {topic} field {f['name']}: shape {f.get('shape')!r} is not a list of "
                             f"positive integers")
        out.append({"name": f["name"], "unit": str(f.get("unit") or ""), "shape": tuple(shape),
                    "dtype": f.get("dtype"), "doc": str(f.get("doc") or "")})
    if len({f["name"] for f in out}) < len(out):
        raise ValueError(f"channel {topic}: 'fields' names a field twice")
    return out


def _schema_types(topic: str, message: str, schema: bytes, listed: list[dict]) -> tuple[list[dict], type]:
    """The listed fields with their dtypes from the schema, and the schema's message class; ValueError where the
    schema does not match the list."""
    try:
        message_class = message_class_from_schema(message, schema)
        desc = message_class.DESCRIPTOR
    except Exception:  # noqa: BLE001 - not a FileDescriptorSet, or without that message
        raise ValueError(f"channel {topic}: its schema is not a protobuf FileDescriptorSet that defines message "
                         f"{message!r}") from None
    out = []
    for f in listed:
        sf = desc.fields_by_name.get(f["name"])
        if sf is None:
            raise ValueError(f"channel {topic}: field {f['name']} of 'fields' is not in the schema's {message} "
                             f"(it has {', '.join(desc.fields_by_name) or 'no fields'})")
        dtype = _DTYPE_OF.get(sf.type)
        if dtype is None:
            raise ValueError(f"channel {topic} field {f['name']}: protobuf type {sf.type} is not read; use double, "
                             f"float, string or int64")
        if f["dtype"] is not None and f["dtype"] != dtype:
            raise ValueError(f"channel {topic} field {f['name']}: 'fields' says dtype {f['dtype']}, the schema "
                             f"says {dtype}")
        if sf.is_repeated != bool(f["shape"]):
            raise ValueError(f"channel {topic} field {f['name']}: " + (
                "repeated in the schema; give its shape in 'fields'" if sf.is_repeated else
                f"'fields' gives shape {list(f['shape'])}, but the schema's field is not repeated"))
        out.append({**f, "dtype": dtype})
    return out, message_class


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
