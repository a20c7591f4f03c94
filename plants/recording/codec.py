"""Columnar protobuf encoding and decoding of numeric channels.

Encoding a run message by message through protobuf objects costs Python calls per message; here a whole column block
is laid out at once with numpy. Every field is written, zeros included (valid protobuf: a reader accepts explicit
defaults), so all messages of a numeric channel have one fixed layout:

    scalar float64 field n:        tag (n << 3 | 1)            then 8 bytes little-endian
    array field n with k values:   tag (n << 3 | 2), varint(k * itemsize), then the k values little-endian

Decoding checks that every message has exactly that layout (length and tag bytes) and then views the bytes as
arrays; messages from other writers (which omit zeros, or reorder fields) fall back to the protobuf parser.
"""

from __future__ import annotations

import numpy as np

from .schema import ChannelSpec

_ITEMSIZE = {"float64": 8, "float32": 4}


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
    """Per field: (name, prefix bytes, offset of the values, byte length of the values, dtype)."""
    out, offset = [], 0
    for number, f in enumerate(spec.fields, start=1):
        nbytes = f.size * _ITEMSIZE[f.dtype]
        if f.shape:
            prefix = _varint(number << 3 | 2) + _varint(nbytes)
        else:
            if f.dtype != "float64":
                raise ValueError(f"scalar field {f.name} must be float64")
            prefix = _varint(number << 3 | 1)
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


def decode(spec: ChannelSpec, datas: list[bytes], message_class=None) -> dict[str, np.ndarray]:
    """Decode n messages of a numeric channel into columns (n, *field.shape), float64 or float32."""
    n = len(datas)
    size = message_size(spec)
    fields = {f.name: f for f in spec.fields}
    if n and all(len(d) == size for d in datas):
        raw = np.frombuffer(b"".join(datas), dtype=np.uint8).reshape(n, size)
        lay = layout(spec)
        if all((raw[:, off - len(pre):off] == np.frombuffer(pre, dtype=np.uint8)).all()
               for _, pre, off, _, _ in lay):
            return {name: raw[:, off:off + nb].copy().view("<f8" if dt == "float64" else "<f4")
                    .reshape((n,) + fields[name].shape).astype(dt)
                    for name, _, off, nb, dt in lay}
    cls = message_class or spec.message_class
    out = {f.name: np.zeros((n,) + f.shape, dtype=f.dtype) for f in spec.fields}
    for i, d in enumerate(datas):
        m = cls.FromString(d)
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
