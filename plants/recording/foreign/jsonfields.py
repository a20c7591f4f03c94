"""JSON topics (message encoding ``json``, schema encoding ``jsonschema``) by field path.

The schema's ``properties`` give the tree: ``number`` and ``integer`` (and ``boolean``) properties are numeric
leaves, ``object``s are sub-messages, ``array``s of numbers are arrays (of fixed length where ``minItems`` equals
``maxItems``); local ``$ref``s (``#/$defs/...``, ``#/definitions/...``) are followed. All messages of a topic are
parsed by one ``json.loads`` call (a JSON array of them), then each chosen field is gathered in one pass.
"""

from __future__ import annotations

import json

import numpy as np

from .fieldtree import FieldPathError, Leaf, Tree, leaves

_NUMERIC = {"number", "integer", "boolean"}
_NUMBER = (int, float, bool)


class JsonSchema:
    """One JSON topic's schema: its field tree and the decoder of chosen fields."""

    has_header_stamp = False

    def __init__(self, topic: str, name: str, text: bytes | str) -> None:
        self.topic, self.name = topic, name
        self.schema = json.loads(text)
        if not isinstance(self.schema, dict):
            raise ValueError("the JSON schema is not an object")
        self.tree = self._tree(self.schema, "", 0)

    def _deref(self, node):
        for _ in range(32):
            if not isinstance(node, dict) or not isinstance(node.get("$ref"), str):
                break
            target = self.schema
            for part in node["$ref"].lstrip("#").strip("/").split("/"):
                target = target.get(part, {}) if part and isinstance(target, dict) else target
            node = target
        return node if isinstance(node, dict) else {}

    def _tree(self, node, prefix: str, depth: int) -> Tree:
        out: Tree = {}
        props = self._deref(node).get("properties", {})
        for name, sub in (props.items() if isinstance(props, dict) else ()):
            sub, path = self._deref(sub), prefix + name
            types = _types(sub)
            if ("object" in types or "properties" in sub) and depth < 32:
                out[name] = self._tree(sub, path + ".", depth + 1)
            elif "array" in types:
                items = self._deref(sub.get("items", {}))
                item_types = _types(items)
                fixed = sub.get("maxItems") if sub.get("minItems") == sub.get("maxItems") else None
                out[name] = Leaf(path, "/".join(sorted(item_types)) + "[]", fixed, True,
                                 bool(item_types) and item_types <= _NUMERIC)
            else:
                out[name] = Leaf(path, "/".join(sorted(types)) or "any", 1, False,
                                 bool(types) and types <= _NUMERIC)
        return out

    def sizes(self, data: bytes) -> dict[str, int]:
        """The length of every numeric array in one message."""
        try:
            obj = json.loads(data)
        except ValueError:
            return {}
        out = {}
        for leaf in leaves(self.tree):
            if leaf.array and leaf.numeric:
                value = _get(obj, leaf.path)
                if isinstance(value, list):
                    out[leaf.path] = len(value)
        return out

    def extract(self, leaves: list[Leaf], datas: list[bytes], t_s: np.ndarray) -> tuple[dict, None]:
        """The chosen leaves of n messages: path -> (n, count) float64. FieldPathError where a message lacks a
        chosen field, holds no number there, or an array's length differs between messages."""
        try:
            objs = json.loads(b"[" + b",".join(datas) + b"]") if datas else []
        except ValueError:
            for i, data in enumerate(datas):
                try:
                    json.loads(data)
                except ValueError as exc:
                    raise ValueError(f"message at t = {t_s[i]:.9g} s is not JSON ({exc})") from None
            raise
        out = {}
        for leaf in leaves:
            values = [_get(o, leaf.path) for o in objs]
            if leaf.array:
                first = len(values[0]) if values and type(values[0]) is list else -1
                ok = all(type(v) is list and len(v) == first and all(type(x) in _NUMBER for x in v)
                         for v in values)
            else:
                ok = all(type(v) in _NUMBER for v in values)
            if not ok:
                raise FieldPathError(self._why(leaf, values, t_s))
            out[leaf.path] = np.array(values, dtype=np.float64).reshape(len(objs), -1)
        return out, None

    def _why(self, leaf: Leaf, values: list, t_s: np.ndarray) -> str:
        first = len(values[0]) if values and isinstance(values[0], list) else None
        for i, v in enumerate(values):
            at = f"the message at t = {t_s[i]:.9g} s"
            if leaf.array and isinstance(v, list) and len(v) != first:
                return (f"field {self.topic}.{leaf.path}: an array whose length changes within the file ({first} "
                        f"values in the first message, {len(v)} in {at}); only arrays of one length are read")
            items = v if leaf.array and isinstance(v, list) else [v]
            if v is None or not all(type(x) in _NUMBER for x in items):
                what = "has no such field" if v is None else f"holds {json.dumps(v)[:40]}"
                return f"field {self.topic}.{leaf.path}: {at} {what}, not a number" + ("s" if leaf.array else "")
        return f"field {self.topic}.{leaf.path}: values that are not numbers"


def _types(node: dict) -> set[str]:
    t = node.get("type", [])
    return {x for x in ([t] if isinstance(t, str) else t) if isinstance(x, str) and x != "null"}


def _get(obj, path: str):
    for part in path.split("."):
        if not isinstance(obj, dict):
            return None
        obj = obj.get(part)
    return obj
