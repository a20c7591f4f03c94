"""One decoded run, as both wings give it: :class:`Recording` (metadata, numeric channels as columns, events, what
went wrong while reading) and its :class:`Channel` s."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .base import RecordingError
from .columns import sample_period_s
from .schema import ChannelSpec


@dataclass
class Channel:
    """One channel's messages as columns: t_ns (n,) int64 and data[field] (n, *shape)."""

    spec: ChannelSpec
    t_ns: np.ndarray
    data: dict[str, np.ndarray]

    @property
    def topic(self) -> str:
        return self.spec.topic

    @property
    def role(self) -> str:
        return self.spec.role

    @property
    def t_s(self) -> np.ndarray:
        return self.t_ns / 1e9

    @property
    def units(self) -> dict[str, str]:
        return {f.name: f.unit for f in self.spec.fields}

    def __len__(self) -> int:
        return len(self.t_ns)

    def matrix(self, fields: list[str] | None = None) -> np.ndarray:
        """Fields side by side as (n, total size) float64, arrays flattened, in spec order by default."""
        return matrix(self.spec, self.data, fields)


def matrix(spec: ChannelSpec, data: dict[str, np.ndarray], fields: list[str] | None = None) -> np.ndarray:
    """One channel's samples data[field] (n, *shape) as rows (n, total size) float64: the fields ``fields`` (default
    all, in spec order) side by side, arrays flattened row-major (the layout of :class:`.columns.Columns`).
    ``Channel.matrix`` of a whole recording, and the monitor of a followed one for each update's new samples."""
    names = fields or [f.name for f in spec.fields]
    return np.concatenate([data[n].reshape(len(data[n]), -1).astype(np.float64) for n in names], axis=1)


@dataclass
class Recording:
    """One run: metadata (JSON values decoded), numeric channels, events, and what went wrong while reading."""

    path: str
    metadata: dict
    channels: dict[str, Channel]
    events: list[dict] = field(default_factory=list)
    message_counts: dict[str, int] = field(default_factory=dict)
    schemas: dict[str, str] = field(default_factory=dict)
    truncated: bool = False
    warnings: list[str] = field(default_factory=list)
    damaged: list[str] = field(default_factory=list)
    """The damaged spans left out (``read(..., damaged="skip")``), one line each."""

    def channel(self, topic: str) -> Channel:
        if topic not in self.channels:
            other = " (it is not numeric, or carries no worldmodel field list)" if topic in self.message_counts else ""
            raise RecordingError(f"{self.path}: no channel {topic}{other}; it has "
                                 f"{', '.join(sorted(self.channels)) or 'no numeric channels'}")
        return self.channels[topic]

    @property
    def duration_s(self) -> float:
        ends = [c.t_ns[-1] for c in self.channels.values() if len(c)]
        starts = [c.t_ns[0] for c in self.channels.values() if len(c)]
        return (max(ends) - min(starts)) / 1e9 if ends else 0.0

    def topics(self, role: str) -> list[str]:
        return [t for t, c in self.channels.items() if c.role == role]

    @property
    def sample_period_s(self) -> float:
        """The sample period, seconds: the metadata's ``sample_period_s``, else the median step of the first
        observation channel's stamps (any channel's without one), see :func:`.columns.sample_period_s`."""
        chans = [c for c in self.channels.values() if c.role == "observation"] or list(self.channels.values())
        return sample_period_s(self.metadata, chans[0].t_ns if chans else ())
