"""ROS 2 topics (``ros2msg`` / ``ros2idl`` schemas, CDR messages) by field path, decoded in batches.

The schema text is parsed with rosbags' message-definition parsers (``rosbags.typesys``). Decoding walks one
message to find where every field lies (CDR: a 4-byte encapsulation header saying big or little endian, then each
primitive aligned to its size counted from the end of that header, strings and sequences behind a uint32
count). The offsets hold for every message whose bytes agree at the header and at every count (the layout
depends on nothing else), so the messages of the same length that agree there are read at once, as strided
numpy views; the next layout is taken from the first message left, and so on. Messages past
:data:`MAX_LAYOUTS` layouts, or with an encapsulation other than plain CDR, go through rosbags' own
deserializer, one by one.
"""

from __future__ import annotations

import struct

import numpy as np
from rosbags.interfaces import Nodetype
from rosbags.typesys import Stores, get_typestore, get_types_from_idl, get_types_from_msg
from rosbags.typesys.msg import normalize_msgtype

from ..codec import same_length_blocks
from .fieldtree import FieldPathError, Leaf, Tree, Unreadable

MAX_LAYOUTS = 32
"""Layouts decoded in batches per message length before the rest go through rosbags' deserializer."""
_DTYPES = {"bool": "u1", "byte": "u1", "char": "u1", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2",
           "int32": "i4", "uint32": "u4", "int64": "i8", "uint64": "u8", "float32": "f4", "float64": "f8"}
_SEP = "=" * 80 + "\n"
_STAMP = ("header.stamp.sec", "header.stamp.nanosec")


def parse_types(name: str, encoding: str, text: str) -> tuple[dict, str]:
    """The rosbags type dictionary of a ``ros2msg`` or ``ros2idl`` schema and the normalized root type name."""
    root = normalize_msgtype(name) if "/" in name else name
    if encoding == "ros2msg":
        return get_types_from_msg(text, root), root
    types: dict = {}
    sections = text.split(_SEP)[1:] if text.startswith(_SEP + "IDL: ") else [text]
    for section in sections:
        head, _, idl = section.partition("\n") if section.startswith("IDL: ") else ("", "", section)
        types.update(get_types_from_idl(idl))
    if root not in types:  # an IDL schema may name its type with '::'
        alt = root.replace("::", "/")
        root = alt if alt in types else root
    return types, root


class RosSchema:
    """One ROS 2 topic's message type: its field tree, whether it starts with a ``std_msgs/Header``, and the
    batch decoder of chosen fields."""

    def __init__(self, topic: str, name: str, encoding: str, text: str) -> None:
        self.topic = topic
        self.types, self.root = parse_types(name, encoding, text)
        if self.root not in self.types:
            raise ValueError(f"the schema does not define {name}")
        self.tree = self._tree(self.root, "")
        first = self.types[self.root][1][:1]
        self.has_header_stamp = bool(first) and first[0][0] == "header" and first[0][1] == (
            Nodetype.NAME, "std_msgs/msg/Header") and isinstance(self.tree["header"].get("stamp"), dict)
        self._store = None

    def _tree(self, name: str, prefix: str) -> Tree:
        out: Tree = {}
        for fname, (kind, arg) in self.types[name][1]:
            path = prefix + fname
            if kind == Nodetype.NAME:
                out[fname] = self._tree(arg, path + ".")
            elif kind == Nodetype.BASE:
                out[fname] = Leaf(path, arg[0], 1, False, arg[0] in _DTYPES)
            else:
                (sub, sarg), n = arg
                base = sub == Nodetype.BASE
                type_ = (sarg[0] if base else sarg) + (f"[{n}]" if kind == Nodetype.ARRAY else "[]")
                out[fname] = Leaf(path, type_, n if kind == Nodetype.ARRAY else None, True,
                                  base and sarg[0] in _DTYPES)
        return out

    def layout(self, data: bytes) -> tuple[dict[str, tuple[int, int]], list[int]]:
        """Where the primitives and primitive arrays of one message lie: path -> (byte offset, element count),
        and the byte offsets of every string and sequence count. Raises Unreadable."""
        if len(data) < 4 or data[0] != 0 or data[1] > 1:
            raise Unreadable("not plain CDR")
        u32 = struct.Struct("<I" if data[1] else ">I").unpack_from
        offsets: dict[str, tuple[int, int]] = {}
        counts: list[int] = []

        def count(pos: int) -> tuple[int, int]:  # (the count, the position after it)
            pos += -pos % 4
            if pos + 8 > len(data):
                raise Unreadable("cut short")
            counts.append(pos + 4)
            return u32(data, pos + 4)[0], pos + 4

        def walk(name: str, prefix: str, pos: int) -> int:
            for fname, (kind, arg) in self.types[name][1]:
                path = prefix + fname
                if kind == Nodetype.NAME:
                    pos = walk(arg, path + ".", pos)
                    continue
                if kind == Nodetype.BASE:
                    sub, n, seq = (kind, arg), 1, False
                else:
                    sub, n = arg
                    seq = kind == Nodetype.SEQUENCE
                    if seq:
                        n, pos = count(pos)
                if sub[0] == Nodetype.BASE and sub[1][0] in _DTYPES:
                    size = int(_DTYPES[sub[1][0]][1])
                    if n:
                        pos += -pos % size
                    offsets[path] = (pos + 4, n)
                    pos += n * size
                elif sub[0] == Nodetype.BASE and sub[1][0] == "string":
                    for _ in range(n):
                        length, pos = count(pos)
                        pos += length
                elif sub[0] == Nodetype.NAME:
                    for i in range(n):
                        pos = walk(sub[1], f"{path}[{i}].", pos)
                else:
                    raise Unreadable(f"type {sub[1][0]} is not laid out here")
                if pos + 4 > len(data):
                    raise Unreadable("cut short")
            return pos

        walk(self.root, "", 0)
        return offsets, counts

    def sizes(self, data: bytes) -> dict[str, int]:
        """The element count of every primitive array in one message (variable-length ones included)."""
        try:
            offsets, _ = self.layout(data)
        except Unreadable:
            return {}
        return {path: n for path, (_, n) in offsets.items()}

    def extract(self, leaves: list[Leaf], datas: list[bytes], t_s: np.ndarray) -> tuple[dict, np.ndarray | None]:
        """The chosen leaves of n messages: path -> (n, count) float64, and the header stamps (n,) int64 ns
        where the type has them. FieldPathError where an array's length differs between messages."""
        n = len(datas)
        stamp = self.has_header_stamp
        want = [leaf.path for leaf in leaves] + (list(_STAMP) if stamp else [])
        got: dict[str, np.ndarray] = {}
        bad: list[tuple[int, str, int]] = []  # (message, path, count) of arrays whose length differs from the first's
        try:
            first, _ = self.layout(datas[0]) if n else ({}, [])
            got = {path: np.zeros((n, first[path][1])) for path in want}
        except Unreadable:
            pass
        slow: list[int] = []
        for rows, joined, raw in same_length_blocks(datas):
            for _ in range(MAX_LAYOUTS):
                if not len(rows):
                    break
                try:
                    offsets, counts = self.layout(datas[rows[0]])
                except Unreadable:
                    break
                key = np.concatenate([np.arange(4)] + [np.arange(c, c + 4) for c in counts]).astype(np.intp)
                match = (raw[:, key] == raw[0, key]).all(axis=1)
                hit = np.flatnonzero(match)
                block = joined if len(hit) == len(rows) else raw[hit].tobytes()
                order = "<" if datas[rows[0]][1] else ">"
                for path in want:
                    off, k = offsets[path]
                    dtype = np.dtype(order + _DTYPES[self._type(path)])
                    view = np.ndarray((len(hit), k), dtype, block, off, (raw.shape[1], dtype.itemsize))
                    self._store_rows(got, bad, path, rows[hit], n, k, view)
                rows, raw = rows[~match], raw[~match]
                joined = raw.tobytes()
            slow.extend(rows.tolist())
        if slow:
            self._deserialize(got, bad, want, datas, sorted(slow), n, t_s)
        if bad:
            i, path, k = min(bad)
            raise FieldPathError(f"field {self.topic}.{path}: an array whose length changes within the file "
                                 f"({got[path].shape[1]} values in the first message, {k} in the message at t = "
                                 f"{t_s[i]:.9g} s); only arrays of one length are read")
        columns = {leaf.path: got[leaf.path] for leaf in leaves}
        stamps = None
        if stamp:
            stamps = (got[_STAMP[0]][:, 0].astype(np.int64) * 1_000_000_000 + got[_STAMP[1]][:, 0].astype(np.int64))
        return columns, stamps

    def _type(self, path: str) -> str:
        leaf = self._leaf(path)
        return leaf.type.split("[")[0]

    def _leaf(self, path: str) -> Leaf:
        node = self.tree
        for part in path.split("."):
            node = node[part]
        return node

    @staticmethod
    def _store_rows(got: dict, bad: list, path: str, rows: np.ndarray, n: int, k: int, values) -> None:
        out = got.get(path)
        if out is None:
            out = got[path] = np.zeros((n, k))
        if out.shape[1] != k:
            bad.append((int(rows[0]), path, k))
        else:
            out[rows] = values

    def _deserialize(self, got: dict, bad: list, want: list[str], datas: list[bytes], rows: list[int], n: int,
                     t_s: np.ndarray) -> None:
        """Messages one by one through rosbags' CDR deserializer."""
        if self._store is None:
            self._store = get_typestore(Stores.EMPTY)
            self._store.register(self.types)
        for i in rows:
            try:
                msg = self._store.deserialize_cdr(datas[i], self.root)
            except Exception as exc:  # noqa: BLE001 - damaged or foreign payloads
                raise Unreadable(f"message at t = {t_s[i]:.9g} s does not decode as {self.root}: {exc}") from None
            for path in want:
                value = msg
                for part in path.split("."):
                    value = getattr(value, part)
                values = np.atleast_1d(np.asarray(value, dtype=np.float64)).reshape(1, -1)
                self._store_rows(got, bad, path, np.array([i]), n, values.shape[1], values)
