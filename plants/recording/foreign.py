"""Foreign MCAP files (ROS 2 bags, Foxglove-SDK and other writers' protobuf or JSON logs), read by topic and field path.

A field path names one numeric leaf, or one fixed-length numeric array, of a topic's messages: the topic, a dot,
then the field names from the message's root, dotted (``/joint_states.position``,
``/imu.angular_velocity.x``, ``/arm_controller/commands.data``). A selection of a nested message takes every
numeric leaf below it, in schema order, each named by its own path. An array contributes one column per element
(``position[0]``, ``position[1]``, ...); arrays must have one length throughout a file.

:func:`list_topics` says what a file holds; :func:`decode` reads the chosen field paths into columns, vectorised
where the encoding has a fixed layout. Time alignment of topics with different rates is :mod:`.resample`'s.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def split_field_path(path: str) -> tuple[str, str]:
    """'/joint_states.position' -> ('/joint_states', 'position'); the topic is everything before the first dot
    after the last slash (ROS 2 topic names hold no dots). A bare topic gives field ''."""
    slash = path.rfind("/")
    dot = path.find(".", slash + 1)
    if dot < 0:
        return path, ""
    return path[:dot], path[dot + 1:]


@dataclass
class NumericField:
    """One selectable numeric field path of a topic: its path below the message root (``position``,
    ``angular_velocity.x``), the element count (1 for a scalar; the array length, or None where it varies across
    messages or is not known without reading them) and the schema's type name (``float64``, ``int32``, ...)."""

    path: str
    size: int | None
    type: str


@dataclass
class TopicInfo:
    """What one topic of a file holds: schema name and encoding (``ros2msg``, ``ros2idl``, ``protobuf``,
    ``jsonschema``), message encoding (``cdr``, ``protobuf``, ``json``), message count, median rate (Hz, from
    log times; None for fewer than 2 messages), whether its messages carry a ROS ``header.stamp``, and its
    numeric field paths."""

    topic: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    messages: int
    rate_hz: float | None
    has_header_stamp: bool
    fields: list[NumericField] = field(default_factory=list)


@dataclass
class Decoded:
    """One topic's chosen fields, decoded: log_time_ns (n,) int64 in file order sorted by time, header_stamp_ns
    (n,) int64 where the messages carry ``header.stamp`` (else None), and columns: the column names (``position[0]``
    ... for arrays, the path for scalars) mapped to (n,) float64 values, in selection then schema order."""

    topic: str
    log_time_ns: np.ndarray
    header_stamp_ns: np.ndarray | None
    columns: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.log_time_ns)

    @property
    def t_ns(self) -> np.ndarray:
        """The stamps alignment uses: ``header.stamp`` where present, ``log_time`` otherwise."""
        return self.header_stamp_ns if self.header_stamp_ns is not None else self.log_time_ns
