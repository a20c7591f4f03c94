"""Geometry, body poses and camera frames of a MuJoCo model, as Foxglove messages for generic viewers.

- :func:`body_names`: one frame name per body (``body_<id>`` for unnamed ones); body 0 is ``world``.
- :func:`geometry`: every geom as plain JSON (name, body, type, size, pos, quat, rgba), enough to draw the scene
  without the model file, and the same as numeric columns.
- :func:`scene_update`: a ``foxglove.SceneUpdate`` with one entity per body holding primitives for its geoms.
- :func:`encode_image`: PNG or JPEG bytes of an RGB frame (PIL when installed, else a small zlib PNG encoder).

MuJoCo quaternions are (w, x, y, z); Foxglove's are (x, y, z, w).
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

GEOM_TYPES = ("plane", "hfield", "sphere", "capsule", "ellipsoid", "cylinder", "box", "mesh", "sdf")
"""mujoco.mjtGeom values 0..8 by name."""
_DEFAULT_RGBA = (0.5, 0.5, 0.5, 1.0)
PLANE_EXTENT_M = 20.0
"""Drawn width of a plane MuJoCo declares infinite (size 0)."""


def body_names(model) -> list[str]:
    """Frame names of the bodies of a mujoco.MjModel, index = body id."""
    names = []
    for i in range(model.nbody):
        name = model.body(i).name
        names.append("world" if i == 0 else (name or f"body_{i}"))
    return names


def _rgba(model, g: int) -> list[float]:
    """The colour MuJoCo draws: the geom's rgba unless it is the default and the geom has a material."""
    rgba = model.geom_rgba[g]
    if tuple(np.round(rgba, 6)) == _DEFAULT_RGBA and model.geom_matid[g] >= 0:
        rgba = model.mat_rgba[model.geom_matid[g]]
    return [float(v) for v in rgba]


def geometry(model) -> tuple[list[dict], dict[str, np.ndarray]]:
    """Every geom (pose relative to its body) as JSON-ready dicts and as numeric columns."""
    names = body_names(model)
    geoms = []
    for g in range(model.ngeom):
        t = int(model.geom_type[g])
        geoms.append({
            "name": model.geom(g).name or f"geom_{g}",
            "body": names[model.geom_bodyid[g]],
            "type": GEOM_TYPES[t] if t < len(GEOM_TYPES) else str(t),
            "size": [float(v) for v in model.geom_size[g]],
            "pos": [float(v) for v in model.geom_pos[g]],
            "quat": [float(v) for v in model.geom_quat[g]],
            "rgba": _rgba(model, g),
            "group": int(model.geom_group[g]),
            "aabb": [float(v) for v in model.geom_aabb[g]],
        })
    columns = {
        "geom_body": np.asarray(model.geom_bodyid, np.float64).copy(),
        "geom_type": np.asarray(model.geom_type, np.float64).copy(),
        "geom_size": np.asarray(model.geom_size, np.float64).copy(),
        "geom_pos": np.asarray(model.geom_pos, np.float64).copy(),
        "geom_quat": np.asarray(model.geom_quat, np.float64).copy(),
        "geom_rgba": np.array([g["rgba"] for g in geoms], np.float64).reshape(model.ngeom, 4),
        "body_parent": np.asarray(model.body_parentid, np.float64).copy(),
    }
    return geoms, columns


def _cross(a, b) -> list[float]:
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _rotate(q_wxyz, v) -> np.ndarray:
    """v rotated by the unit quaternion (w, x, y, z)."""
    w, u, v = q_wxyz[0], list(q_wxyz[1:]), [float(c) for c in v]
    inner = [c + w * d for c, d in zip(_cross(u, v), v)]
    return np.array(v) + 2.0 * np.array(_cross(u, inner))


def _pose(msg, pos, q_wxyz) -> None:
    msg.position.x, msg.position.y, msg.position.z = (float(v) for v in pos)
    w, x, y, z = (float(v) for v in q_wxyz)
    msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = x, y, z, w


def _colour(msg, rgba) -> None:
    msg.r, msg.g, msg.b, msg.a = rgba


def scene_update(geoms: list[dict], bodies: list[str], t_ns: int = 0, min_hidden_group: int = 3):
    """foxglove.SceneUpdate: an entity per body (frame_id = body frame, frame-locked) with its geoms' primitives.

    box -> cube, sphere / ellipsoid -> sphere (per-axis diameters), cylinder -> cylinder, capsule -> cylinder and
    two end spheres, plane -> thin cube (PLANE_EXTENT_M where infinite), mesh / hfield / sdf -> their bounding box.
    Geoms in groups >= min_hidden_group (hidden by MuJoCo's default visualisation) are left out.
    """
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    update = SceneUpdate()
    entities = {}
    for body in bodies:
        e = update.entities.add(id=body, frame_id=body, frame_locked=True)
        e.timestamp.FromNanoseconds(t_ns)
        entities[body] = e
    for g in geoms:
        if g["group"] >= min_hidden_group or g["rgba"][3] <= 0.0:
            continue
        e, kind, s, pos, q = entities[g["body"]], g["type"], g["size"], g["pos"], g["quat"]
        if kind in ("box", "plane", "mesh", "hfield", "sdf"):
            c = e.cubes.add()
            if kind == "box":
                dims, centre = [2 * s[0], 2 * s[1], 2 * s[2]], pos
            elif kind == "plane":
                dims = [2 * s[0] if s[0] > 0 else PLANE_EXTENT_M, 2 * s[1] if s[1] > 0 else PLANE_EXTENT_M, 1e-3]
                centre = pos
            else:
                a = g["aabb"]
                dims, centre = [2 * a[3], 2 * a[4], 2 * a[5]], np.asarray(pos) + _rotate(q, a[:3])
            c.size.x, c.size.y, c.size.z = dims
            _pose(c.pose, centre, q)
            _colour(c.color, g["rgba"])
        elif kind in ("sphere", "ellipsoid"):
            sp = e.spheres.add()
            d = [2 * s[0]] * 3 if kind == "sphere" else [2 * s[0], 2 * s[1], 2 * s[2]]
            sp.size.x, sp.size.y, sp.size.z = d
            _pose(sp.pose, pos, q)
            _colour(sp.color, g["rgba"])
        elif kind in ("cylinder", "capsule"):
            cy = e.cylinders.add(bottom_scale=1.0, top_scale=1.0)
            cy.size.x, cy.size.y, cy.size.z = 2 * s[0], 2 * s[0], 2 * s[1]
            _pose(cy.pose, pos, q)
            _colour(cy.color, g["rgba"])
            if kind == "capsule":
                for sign in (-1.0, 1.0):
                    sp = e.spheres.add()
                    sp.size.x = sp.size.y = sp.size.z = 2 * s[0]
                    _pose(sp.pose, np.asarray(pos) + _rotate(q, [0.0, 0.0, sign * s[1]]), q)
                    _colour(sp.color, g["rgba"])
    return update


# --- images --------------------------------------------------------------------------------------------------

def png_bytes(rgb: np.ndarray, level: int = 6) -> bytes:
    """A minimal PNG (8-bit RGB, no filter) with zlib: the fallback when PIL is not installed."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    h, w = rgb.shape[:2]
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rgb.reshape(h, w * 3)], axis=1).tobytes()

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, level)) + chunk(b"IEND", b""))


def encode_image(rgb: np.ndarray, fmt: str = "png") -> bytes:
    """PNG or JPEG bytes of an (h, w, 3) uint8 frame."""
    try:
        from PIL import Image
    except ImportError:
        if fmt != "png":
            raise RuntimeError(f"image format {fmt!r} needs Pillow (pip install pillow); png works without it")
        return png_bytes(rgb)
    import io

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8)).save(buf, format="PNG" if fmt == "png" else "JPEG",
                                                                    **({"quality": 90} if fmt == "jpeg" else {}))
    return buf.getvalue()
