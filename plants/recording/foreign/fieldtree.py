"""The field tree of a foreign topic's schema, whatever its encoding, and field paths resolved against it.

A tree maps each field name of a message to its sub-message's tree or to a :class:`Leaf` (a primitive, or an
array of primitives; arrays of messages and strings are leaves that are not numeric). The encodings' modules
(:mod:`.cdr`, :mod:`.protofields`, :mod:`.jsonfields`) build trees from their schemas; :func:`resolve` turns one
field path of a selection into the numeric leaves it names, or raises :class:`FieldPathError`.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..base import RecordingError


class FieldPathError(RecordingError, ValueError):
    """A field path that names no numeric field of its topic (or an array whose length changes within the file);
    the message is one line naming the topic, the path and what the topic has."""


class Unreadable(Exception):
    """A message that does not decode as its schema says (cut short, damaged, an encapsulation not read)."""


@dataclass(frozen=True)
class Leaf:
    """One field that is not a message: its path below the message root, the schema's type name, its element
    count where the schema fixes it (1 for a scalar, n for a fixed array; None for a variable-length array),
    whether it is an array, and whether its values are numbers."""

    path: str
    type: str
    size: int | None
    array: bool
    numeric: bool


Tree = dict  # name -> Tree | Leaf, in schema order


def leaves(tree: Tree) -> list[Leaf]:
    """Every leaf of a tree, depth first in schema order."""
    out = []
    for node in tree.values():
        out.extend(leaves(node) if isinstance(node, dict) else [node])
    return out


def column_names(leaf: Leaf, count: int) -> list[str]:
    """The column names of a leaf with ``count`` elements: its path for a scalar, ``path[i]`` for an array."""
    return [f"{leaf.path}[{i}]" for i in range(count)] if leaf.array else [leaf.path]


def menu(tree: Tree, sizes: dict[str, int] | None = None, skip: tuple[str, ...] = (), limit: int = 24) -> str:
    """The numeric field paths of a tree for an error line: ``position[7], velocity[7], angular_velocity.x``."""
    names = []
    for leaf in leaves(tree):
        if leaf.numeric and not leaf.path.startswith(skip):
            n = leaf.size if leaf.size is not None else (sizes or {}).get(leaf.path)
            names.append(leaf.path + (f"[{'' if n is None else n}]" if leaf.array else ""))
    if not names:
        return "no numeric fields"
    more = f", ... ({len(names) - limit} more)" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def resolve(topic: str, tree: Tree, path: str, sizes: dict[str, int] | None = None,
            skip: tuple[str, ...] = ()) -> list[Leaf]:
    """The numeric leaves a field path names: the leaf itself, or every numeric leaf below a message (for '',
    below the root, leaving out the paths that start with ``skip``: a ROS header). Raises FieldPathError."""
    node: Tree | Leaf = tree
    if path:
        for i, part in enumerate(path.split(".")):
            if not isinstance(node, dict) or part not in node:
                where = ".".join(path.split(".")[:i]) or "the message root"
                has = (f"{where} is a {node.type}" if isinstance(node, Leaf) else
                       f"{where} has {', '.join(node) or 'no fields'}")
                raise FieldPathError(f"topic {topic} has no field {path!r} ({has}); its numeric fields: "
                                     f"{menu(tree, sizes, skip)}")
            node = node[part]
    if isinstance(node, Leaf):
        if not node.numeric:
            raise FieldPathError(f"field {topic}.{path} is not numeric ({node.type}); numeric fields of {topic}: "
                                 f"{menu(tree, sizes, skip)}")
        return [node]
    found = [leaf for leaf in leaves(node) if leaf.numeric and (path or not leaf.path.startswith(skip))]
    if not found:
        raise FieldPathError(f"{topic}{'.' + path if path else ''} holds no numeric fields; numeric fields of "
                             f"{topic}: {menu(tree, sizes, skip)}")
    return found
