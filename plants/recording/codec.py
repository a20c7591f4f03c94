"""Columnar protobuf encoding and decoding of numeric channels.

Encoding a run message by message through protobuf objects costs Python calls per message; here a whole column block
is laid out at once with numpy. Every field is written, zeros included (valid protobuf: a reader accepts explicit
defaults), in field-number order, so all messages of a numeric channel have one fixed layout:

    scalar double field n:         tag (n << 3 | 1)            then 8 bytes little-endian
    scalar float field n:          tag (n << 3 | 5)            then 4 bytes little-endian
    array field n with k values:   tag (n << 3 | 2), varint(k * itemsize), then the k values little-endian

Field numbers are the spec's (:attr:`ChannelSpec.numbers`: the embedded schema's, for a spec read from a file).
Decoding groups the messages by layout: it walks the tags of one message, checks which messages of the same length
have the same tag bytes at the same places (numpy, all at once) and views their bytes as arrays, then takes the
next layout. So messages of other writers decode as fast, where they omit zero scalars (proto3 does) or order
fields differently; a message that is not a plain sequence of the listed fields (unknown fields, unpacked arrays,
damage) goes through the protobuf parser.
"""

from __future__ import annotations

import numpy as np

from .schema import ChannelSpec

_ITEMSIZE = {"float64": 8, "float32": 4}
_WIRE_SCALAR = {"float64": 1, "float32": 5}
_MAX_LAYOUTS = 64
"""Layouts the fast path tries per message length before the rest goes to the protobuf parser."""


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def layout(spec: ChannelSpec) -> list[tuple[str, bytes, int, int, str]]:
    """Per field, in field-number order: (name, prefix bytes, offset of the values, byte length of the values,
    dtype) of the message that holds every field."""
    out, offset = [], 0
    for number, f in sorted(zip(spec.numbers, spec.fields), key=lambda nf: nf[0]):
        if f.dtype not in _ITEMSIZE:
            raise ValueError(f"field {f.name}: dtype {f.dtype} is not numeric")
        nbytes = f.size * _ITEMSIZE[f.dtype]
        if f.shape:
            prefix = _varint(number << 3 | 2) + _varint(nbytes)
        else:
            prefix = _varint(number << 3 | _WIRE_SCALAR[f.dtype])
        offset += len(prefix)
        out.append((f.name, prefix, offset, nbytes, f.dtype))
        offset += nbytes
    return out


def message_size(spec: ChannelSpec) -> int:
    name, prefix, offset, nbytes, dtype = layout(spec)[-1]
    return offset + nbytes


def encode(spec: ChannelSpec, columns: dict[str, np.ndarray]) -> np.ndarray:
    """Encode n messages at once: columns[field] has shape (n, *field.shape). Returns (n, message_size) uint8."""
    if not spec.numeric:
        raise ValueError(f"channel {spec.topic} has non-numeric fields; encode its messages one by one")
    fields = {f.name: f for f in spec.fields}
    missing = set(fields) - set(columns)
    if missing:
        raise ValueError(f"channel {spec.topic}: no values for {sorted(missing)}")
    n = len(next(iter(columns.values())))
    out = np.empty((n, message_size(spec)), dtype=np.uint8)
    for name, prefix, offset, nbytes, dtype in layout(spec):
        values = np.asarray(columns[name], dtype="<f8" if dtype == "float64" else "<f4")
        if values.shape != (n,) + fields[name].shape:
            raise ValueError(f"channel {spec.topic} field {name}: shape {values.shape}, expected "
                             f"{(n,) + fields[name].shape}")
        out[:, offset - len(prefix):offset] = np.frombuffer(prefix, dtype=np.uint8)
        out[:, offset:offset + nbytes] = values.reshape(n, -1).view(np.uint8)
    return out


def _read_varint(data: bytes, pos: int) -> tuple[int, int]:
    value = shift = 0
    while pos < len(data) and shift < 64:
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return value, pos
        shift += 7
    return -1, pos


def _walk(spec: ChannelSpec, data: bytes) -> list[tuple[str, int, int, int]] | None:
    """The layout of one message as (name, prefix start, values offset, values byte length), in wire order; None
    where it is not a plain sequence of the spec's fields (each at most once, arrays packed and of full size)."""
    expect = {}
    for number, f in zip(spec.numbers, spec.fields):
        nbytes = f.size * _ITEMSIZE[f.dtype]
        expect[number] = (f.name, 2 if f.shape else _WIRE_SCALAR[f.dtype], nbytes)
    out, seen, pos = [], set(), 0
    while pos < len(data):
        start = pos
        tag, pos = _read_varint(data, pos)
        field = expect.get(tag >> 3) if tag > 0 else None
        if field is None or field[0] in seen or tag & 7 != field[1]:
            return None
        name, _, nbytes = field
        if tag & 7 == 2:
            length, pos = _read_varint(data, pos)
            if length != nbytes:
                return None
        if pos + nbytes > len(data):
            return None
        out.append((name, start, pos, nbytes))
        seen.add(name)
        pos += nbytes
    return out


def same_length_blocks(datas: list[bytes]):
    """The messages grouped by byte length, for decoding a group at once: yields (rows (m,) int64 indices into
    ``datas``, their bytes joined, the same bytes as (m, length) uint8), one group per distinct length."""
    n = len(datas)
    lengths = np.fromiter(map(len, datas), dtype=np.int64, count=n)
    for size in np.unique(lengths).tolist():
        rows = np.flatnonzero(lengths == size)
        joined = b"".join(datas) if len(rows) == n else b"".join([datas[i] for i in rows.tolist()])
        yield rows, joined, np.frombuffer(joined, dtype=np.uint8).reshape(len(rows), size)


def decode(spec: ChannelSpec, datas: list[bytes], message_class=None) -> dict[str, np.ndarray]:
    """Decode n messages of a numeric channel into columns (n, *field.shape), float64 or float32. A scalar the
    message leaves out is 0 (protobuf's default); an array it leaves out is an error."""
    n = len(datas)
    fields = {f.name: f for f in spec.fields}
    out = {f.name: np.zeros((n,) + f.shape, dtype=f.dtype) for f in spec.fields}
    arrays = {f.name for f in spec.fields if f.shape}
    slow: list[int] = []
    for rows, _, raw in same_length_blocks(datas):
        for _ in range(_MAX_LAYOUTS):
            lay = _walk(spec, datas[rows[0]])
            if lay is None or not arrays <= {name for name, *_ in lay}:
                break
            match = np.ones(len(rows), dtype=bool)
            for _, start, off, _ in lay:
                match &= (raw[:, start:off] == raw[0, start:off]).all(axis=1)
            every = bool(match.all())
            hit = raw if every else raw[match]
            for name, _, off, nb in lay:
                dt = fields[name].dtype
                values = (hit[:, off:off + nb].copy().view("<f8" if dt == "float64" else "<f4")
                          .reshape((len(hit),) + fields[name].shape))
                if every and len(rows) == n:  # one layout for all: the arrays as they are
                    out[name] = values.astype(dt, copy=False)
                else:
                    out[name][rows[match]] = values
            if every:
                rows = rows[:0]
                break
            rows, raw = rows[~match], raw[~match]
        slow.extend(rows.tolist())
    if slow:
        cls = message_class or spec.message_class
        for i in sorted(slow):
            m = cls.FromString(datas[i])
            for f in spec.fields:
                v = getattr(m, f.name)
                if f.shape:
                    if len(v) != f.size:
                        raise ValueError(f"channel {spec.topic} field {f.name}: message {i} has {len(v)} values, "
                                         f"expected {f.size}")
                    out[f.name][i] = np.asarray(v, dtype=f.dtype).reshape(f.shape)
                else:
                    out[f.name][i] = v
    return out
