"""Every plant its own clock: the monitor's times are the recording's (``log_time``), in seconds.

A plant whose recordings give their sample period in minutes (the reactor: ``config.sample_period_min`` in the
metadata) also gets its times in minutes, as an added field (``t_min``, ``start_min``, ...); every other plant
(dm_control, Gymnasium, foreign files) counts seconds only.
"""

from __future__ import annotations


def in_minutes(metadata: dict | None) -> bool:
    """Whether the recording's plant counts minutes (its metadata's campaign has ``sample_period_min``)."""
    cfg = (metadata or {}).get("config")
    return isinstance(cfg, dict) and "sample_period_min" in cfg


def stamp(t_s: float, minutes: bool) -> dict:
    """{"t_s"} of a time, seconds, with "t_min" where the plant counts minutes."""
    return {"t_s": float(t_s), **({"t_min": float(t_s) / 60} if minutes else {})}


def label(t_s: float, minutes: bool) -> str:
    """A time for a message: '12.35 min' for a plant that counts minutes, else '741.0 s'."""
    return f"{t_s / 60:.2f} min" if minutes else f"{t_s:.4g} s"
