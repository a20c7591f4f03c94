"""Column-wise protobuf encoders for Foxglove's well-known schemas (byte layouts live in this package only).

:func:`frame_transforms` gives the bytes of one ``foxglove.FrameTransforms`` message per sample (parent ``world``,
one transform per body), laid out with numpy instead of building protobuf objects step by step.
"""

from __future__ import annotations

import numpy as np

from ..codec import _varint

# --- foxglove.FrameTransforms, column-wise -------------------------------------------------------------------
# FrameTransforms { repeated FrameTransform transforms = 1; }
# FrameTransform  { Timestamp timestamp = 1; string parent_frame_id = 2; string child_frame_id = 3;
#                   Vector3 translation = 4; Quaternion rotation = 5; }
# Timestamp { int64 seconds = 1; int32 nanos = 2; }   Vector3 { double x, y, z = 1..3 }   Quaternion { x, y, z, w }
# Every double is written (zeros included, valid protobuf), so within a group of samples whose Timestamp encodes
# to the same length every message has one layout: a template row plus values copied in with numpy.

def _varint_columns(v: np.ndarray, length: int) -> np.ndarray:
    """(n,) non-negative ints that all encode to `length` varint bytes -> (n, length) uint8."""
    v = v.astype(np.uint64)
    shifts = (7 * np.arange(length)).astype(np.uint64)
    out = ((v[:, None] >> shifts) & np.uint64(0x7F)).astype(np.uint8)
    out[:, :-1] |= 0x80
    return out


def _varint_length(v: np.ndarray) -> np.ndarray:
    n = np.ones(len(v), dtype=np.int64)
    rest = v.astype(np.uint64) >> np.uint64(7)
    while rest.any():
        n += rest > 0
        rest >>= np.uint64(7)
    return n


def frame_transforms(t_ns: np.ndarray, children: list[str], xpos: np.ndarray, xquat_wxyz: np.ndarray,
                     parent: str = "world") -> list[bytes]:
    """Serialized foxglove.FrameTransforms per sample: t_ns (n,), xpos (n, b, 3), xquat (n, b, 4) as (w, x, y, z)."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    n, b = len(t_ns), len(children)
    if t_ns.size and t_ns.min() < 0:
        raise ValueError("frame_transforms: negative time")
    xpos = np.asarray(xpos, dtype="<f8").reshape(n, b, 3)
    quat = np.asarray(xquat_wxyz, dtype="<f8").reshape(n, b, 4)[:, :, [1, 2, 3, 0]]  # -> x, y, z, w
    sec, nanos = t_ns // 10**9, t_ns % 10**9
    len_sec = np.where(sec > 0, 1 + _varint_length(sec), 0)
    len_nanos = np.where(nanos > 0, 1 + _varint_length(nanos), 0)
    out: list[bytes | None] = [None] * n
    parent_field = b"\x12" + _varint(len(parent.encode())) + parent.encode()
    vec = b"".join(bytes([tag]) + bytes(8) for tag in (0x09, 0x11, 0x19))              # 27 bytes
    qua = b"".join(bytes([tag]) + bytes(8) for tag in (0x09, 0x11, 0x19, 0x21))        # 36 bytes
    for ls, ln in sorted(set(zip(len_sec.tolist(), len_nanos.tolist()))):
        rows = np.flatnonzero((len_sec == ls) & (len_nanos == ln))
        m = ls + ln
        ts_field = b"\x0a" + _varint(m) + bytes(m)
        template, ts_offsets, val_offsets = bytearray(), [], []
        for name in children:
            child = name.encode()
            body = bytearray(ts_field)
            ts_at = len(body) - m
            body += parent_field + b"\x1a" + _varint(len(child)) + child
            body += b"\x22" + _varint(len(vec))
            t_at = len(body)
            body += vec + b"\x2a" + _varint(len(qua))
            q_at = len(body)
            body += qua
            head = b"\x0a" + _varint(len(body))
            base = len(template) + len(head)
            ts_offsets.append(base + ts_at)
            val_offsets.append([base + t_at + 1 + 9 * j for j in range(3)]
                               + [base + q_at + 1 + 9 * j for j in range(4)])
            template += head + body
        arr = np.tile(np.frombuffer(bytes(template), dtype=np.uint8), (len(rows), 1))
        ts = np.empty((len(rows), m), dtype=np.uint8)
        if ls:
            ts[:, 0] = 0x08
            ts[:, 1:ls] = _varint_columns(sec[rows], ls - 1)
        if ln:
            ts[:, ls] = 0x10
            ts[:, ls + 1:] = _varint_columns(nanos[rows], ln - 1)
        values = np.concatenate([xpos[rows], quat[rows]], axis=2)  # (rows, b, 7)
        for k in range(b):
            arr[:, ts_offsets[k]:ts_offsets[k] + m] = ts
            for j, off in enumerate(val_offsets[k]):
                arr[:, off:off + 8] = np.ascontiguousarray(values[:, k, j]).view(np.uint8).reshape(-1, 8)
        blob, size = arr.tobytes(), arr.shape[1]
        for r, i in enumerate(rows.tolist()):
            out[i] = blob[r * size:(r + 1) * size]
    return out  # type: ignore[return-value]
