"""Aligning a followed recording's channels into time steps for the monitor.

The follower (:class:`plants.recording.own.follow.Follower`) delivers each channel's new samples as they arrive; an
:class:`Aligner` turns them into time steps: step ``t`` is ready when every channel it waits for has a sample at
``t``, or has stopped (other channels are ``stall_steps`` samples ahead and it delivered nothing for
``stall_seconds``), or the stream ended. Channels that stop or come back are reported as events.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass
class Steps:
    """Aligned time steps: t_ns (n,), rows[topic] (n, size) float64 (NaN where absent), present[topic] (n,) bool."""

    t_ns: np.ndarray
    rows: dict[str, np.ndarray]
    present: dict[str, np.ndarray]
    events: list[dict]
    """Channel events at these steps: {"kind": "channel_stopped" | "channel_resumed", "topic", "t_s", "message"}."""

    def __len__(self) -> int:
        return len(self.t_ns)


class Aligner:
    """Groups per-channel samples into time steps for the channels ``sizes`` (topic -> row size).

    A channel that has no sample at a step's time is absent there. The aligner waits for a channel that is behind
    until the others are ``stall_steps`` samples ahead of it and it has delivered nothing for ``stall_seconds``;
    then it goes on without it (event ``channel_stopped``), and takes it up again when its samples come back
    (``channel_resumed``; samples for times already passed are dropped and counted).
    """

    def __init__(self, sizes: dict[str, int], stall_steps: int = 20, stall_seconds: float = 5.0, clock=time.monotonic):
        self.sizes, self.stall_steps, self.stall_seconds, self.clock = dict(sizes), stall_steps, stall_seconds, clock
        self._times = {t: deque() for t in sizes}
        self._rows = {t: deque() for t in sizes}
        start = clock()
        self._arrived = {t: start for t in sizes}
        self._absent = {t: False for t in sizes}
        self._dropped = {t: 0 for t in sizes}
        self._last: int | None = None
        self.finished = False

    def add(self, topic: str, t_ns: np.ndarray, rows: np.ndarray) -> None:
        """New samples of ``topic``: t_ns (n,), rows (n, size)."""
        if topic not in self._times or not len(t_ns):
            return
        self._arrived[topic] = self.clock()
        for t, r in zip(np.asarray(t_ns).tolist(), rows):
            if self._last is not None and t <= self._last:
                self._dropped[topic] += 1  # a time already passed: too late to use
            else:
                self._times[topic].append(t)
                self._rows[topic].append(r)

    def finish(self) -> None:
        """No more samples will come: every step still buffered can be emitted."""
        self.finished = True

    def _can_skip(self, topic: str, now: float) -> bool:
        if self.finished or self._absent[topic]:
            return True
        ahead = max(len(q) for q in self._times.values())
        return ahead >= self.stall_steps and now - self._arrived[topic] >= self.stall_seconds

    def ready(self) -> Steps:
        """Every step that can be emitted now, in time order."""
        now = self.clock()
        times, events = [], []
        rows = {t: [] for t in self.sizes}
        present = {t: [] for t in self.sizes}
        while True:
            heads = [q[0] for q in self._times.values() if q]
            if not heads:
                break
            tau = min(heads)
            waiting = [t for t, q in self._times.items() if not q and not self._can_skip(t, now)]
            if waiting:
                break
            for topic, q in self._times.items():
                here = bool(q) and q[0] == tau
                if here:
                    q.popleft()
                    rows[topic].append(self._rows[topic].popleft())
                else:
                    rows[topic].append(np.full(self.sizes[topic], np.nan))
                if here == self._absent[topic]:  # a change: absent -> present or present -> absent
                    kind = "channel_resumed" if here else "channel_stopped"
                    dropped = self._dropped[topic]
                    more = f" ({dropped} late samples dropped)" if here and dropped else ""
                    events.append({"kind": kind, "topic": topic, "t_s": tau / 1e9,
                                   "message": f"{topic} {'resumed' if here else 'stopped'} at "
                                              f"t = {tau / 1e9:.6g} s{more}"})
                    self._absent[topic] = not here
                present[topic].append(here)
            times.append(tau)
            self._last = tau
        n = len(times)
        return Steps(np.array(times, dtype=np.int64),
                     {t: np.array(r).reshape(n, self.sizes[t]) for t, r in rows.items()},
                     {t: np.array(p, dtype=bool) for t, p in present.items()}, events)
