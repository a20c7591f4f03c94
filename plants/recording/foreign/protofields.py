"""Protobuf topics of other writers (schema encoding ``protobuf``: a FileDescriptorSet) by field path.

Where every field of the message is a ``double`` or ``float`` (scalar or packed repeated) at its root, the
messages go through :mod:`..codec`'s batch decoder (one numpy view per layout); otherwise each message goes
through the protobuf parser and the chosen fields are read from it by name. Integers, booleans and enums are
numeric; strings, bytes, maps and repeated messages are not.
"""

from __future__ import annotations

import numpy as np
from google.protobuf import descriptor_pb2

from .. import codec
from ..schema import ChannelSpec, FieldSpec, message_class_from_schema
from .fieldtree import FieldPathError, Leaf, Tree, leaves

_F = descriptor_pb2.FieldDescriptorProto
_NAMES = {_F.TYPE_DOUBLE: "double", _F.TYPE_FLOAT: "float", _F.TYPE_INT32: "int32", _F.TYPE_INT64: "int64",
          _F.TYPE_UINT32: "uint32", _F.TYPE_UINT64: "uint64", _F.TYPE_SINT32: "sint32", _F.TYPE_SINT64: "sint64",
          _F.TYPE_FIXED32: "fixed32", _F.TYPE_FIXED64: "fixed64", _F.TYPE_SFIXED32: "sfixed32",
          _F.TYPE_SFIXED64: "sfixed64", _F.TYPE_BOOL: "bool", _F.TYPE_ENUM: "enum"}
_CODEC = {_F.TYPE_DOUBLE: "float64", _F.TYPE_FLOAT: "float32"}


class ProtoSchema:
    """One protobuf topic's message type: its field tree and the decoder of chosen fields."""

    has_header_stamp = False

    def __init__(self, topic: str, name: str, data: bytes) -> None:
        self.topic, self.name, self.data = topic, name, data
        self.cls = message_class_from_schema(name, data)
        self.tree = self._tree(self.cls.DESCRIPTOR, "")

    def _tree(self, desc, prefix: str) -> Tree:
        out: Tree = {}
        for f in desc.fields:
            path, repeated = prefix + f.name, f.is_repeated
            if f.type == _F.TYPE_MESSAGE:
                if repeated:
                    kind = "map" if f.message_type.GetOptions().map_entry else f.message_type.full_name + "[]"
                    out[f.name] = Leaf(path, kind, None, True, False)
                else:
                    out[f.name] = self._tree(f.message_type, path + ".")
                continue
            type_ = _NAMES.get(f.type, "string" if f.type == _F.TYPE_STRING else "bytes")
            out[f.name] = Leaf(path, type_ + ("[]" if repeated else ""), None if repeated else 1, repeated,
                               f.type in _NAMES)
        return out

    def sizes(self, data: bytes) -> dict[str, int]:
        """The element count of every repeated numeric field in one message."""
        try:
            msg = self.cls.FromString(data)
        except Exception:  # noqa: BLE001 - a damaged first message: no sizes
            return {}
        out = {}
        for leaf in leaves(self.tree):
            if leaf.array and leaf.numeric:
                out[leaf.path] = len(_get(msg, leaf.path))
        return out

    def extract(self, leaves: list[Leaf], datas: list[bytes], t_s: np.ndarray) -> tuple[dict, None]:
        """The chosen leaves of n messages: path -> (n, count) float64. FieldPathError where a repeated field's
        length differs between messages."""
        fast = self._batch(leaves, datas)
        if fast is not None:
            return fast, None
        n = len(datas)
        out: dict[str, np.ndarray] = {}
        for i, data in enumerate(datas):
            try:
                msg = self.cls.FromString(data)
            except Exception as exc:  # noqa: BLE001
                raise ValueError(f"message at t = {t_s[i]:.9g} s does not parse as {self.name}: {exc}") from None
            for leaf in leaves:
                value = _get(msg, leaf.path)
                row = np.asarray(list(value) if leaf.array else [value], dtype=np.float64)
                col = out.get(leaf.path)
                if col is None:
                    col = out[leaf.path] = np.zeros((n, len(row)))
                elif col.shape[1] != len(row):
                    raise FieldPathError(f"field {self.topic}.{leaf.path}: an array whose length changes within "
                                         f"the file ({col.shape[1]} values in the first message, {len(row)} in the "
                                         f"message at t = {t_s[i]:.9g} s); only arrays of one length are read")
                col[i] = row
        return {leaf.path: out.get(leaf.path, np.zeros((0, 0))) for leaf in leaves}, None

    def _batch(self, leaves: list[Leaf], datas: list[bytes]) -> dict | None:
        """The codec's batch decoding, where the message is a flat set of double/float fields; else None."""
        desc = self.cls.DESCRIPTOR
        if not datas or any(f.type not in _CODEC for f in desc.fields):
            return None
        sizes = self.sizes(datas[0])
        if any(sizes.get(f.name, 1) == 0 for f in desc.fields):
            return None
        fields = tuple(FieldSpec(f.name, shape=(sizes[f.name],) if f.is_repeated else (),
                                 dtype=_CODEC[f.type]) for f in desc.fields)
        spec = ChannelSpec(self.topic, self.name, "observation", fields, schema=self.data)
        try:
            data = codec.decode(spec, datas, message_class=self.cls)
        except Exception:  # noqa: BLE001 - lengths that change, damage: the parser says which message
            return None
        return {leaf.path: data[leaf.path].reshape(len(datas), -1).astype(np.float64) for leaf in leaves}


def _get(msg, path: str):
    for part in path.split("."):
        msg = getattr(msg, part)
    return msg
