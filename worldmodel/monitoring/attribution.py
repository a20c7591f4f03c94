"""The record of an alarm episode: when it started, was raised and ended, its highest score, and the readings that
raised it (those whose own innovation CUSUM crossed its threshold first, then those most surprising over it).

Shapes: T steps, F fields.
"""

from __future__ import annotations

import math

import numpy as np

from . import episodes as E


def alarms(flags: np.ndarray, smoothed: np.ndarray, z: np.ndarray, names: list[str], t_s: np.ndarray,
           merge_gap: int = 0, top: int = 3, open_end: bool = False, shift_z: np.ndarray | None = None,
           min_duration: int = 1, minutes: bool = False, cusum_ratio: np.ndarray | None = None) -> list[dict]:
    """The alarm episodes (``episodes``) of per-step flags (T,): {"start_step", "end_step" (inclusive),
    "raised_step" (start + min_duration - 1), "start_s", "end_s", "raised_s" (the recording's clock, seconds),
    "score" (highest smoothed score), "channels" (the ``top`` fields by their mean over the alarm of the
    standardised surprise, or of their part of the shift statistic where that is larger), "contributions" {field:
    mean standardised surprise, "kl" too}, "shift_contributions" {field: mean part of the shift statistic} (with
    ``shift_z``), "cusum_contributions" {field: its innovation CUSUM's highest over the alarm, over the CUSUM's
    threshold} (with ``cusum_ratio``), "open" (still on at the last step)}; with ``minutes`` (a plant whose clock
    counts minutes, the reactor) also "start_min", "end_min", "raised_min".

    z: (T, F + 1) standardised terms; names: the F field names; t_s: (T,) step times, seconds; shift_z: (T, F)
    each field's part of the shift statistic (``ShiftModel.field_scores``); cusum_ratio: (T, F) each field's
    innovation CUSUM over the CUSUM's threshold: the fields at 1 or more crossed it alone, and lead the "channels".
    A stretch shorter than
    ``min_duration`` that is still going on at the end (``open_end``) is not an alarm yet.
    """
    pairs = E.episodes(flags, merge_gap, min_duration)
    starts, ends = [a for a, _ in pairs], [b for _, b in pairs]
    out = []
    for a, b in zip(starts, ends):
        with np.errstate(invalid="ignore"):
            mean_z = np.nanmean(np.where(np.isfinite(z[a:b + 1]), z[a:b + 1], np.nan), 0) \
                if np.isfinite(z[a:b + 1]).any() else np.full(z.shape[1], np.nan)
        contrib = {n: round(float(v), 3) for n, v in zip([*names, "kl"], mean_z) if np.isfinite(v)}
        by_field = {n: contrib[n] for n in names if n in contrib}
        r = a + min_duration - 1
        alarm = {"start_step": a, "end_step": b, "raised_step": r, "start_s": float(t_s[a]), "end_s": float(t_s[b]),
                 "raised_s": float(t_s[r])}
        if minutes:
            alarm.update(start_min=float(t_s[a]) / 60, end_min=float(t_s[b]) / 60, raised_min=float(t_s[r]) / 60)
        alarm.update(score=float(np.max(smoothed[a:b + 1])), channels=[], contributions=contrib)
        if shift_z is not None:
            parts = {n: round(float(v), 3) for n, v in zip(names, shift_z[a:b + 1].mean(0)) if np.isfinite(v)}
            for n, v in parts.items():
                by_field[n] = max(by_field.get(n, -math.inf), v)
            alarm["shift_contributions"] = parts
        crossed: dict[str, float] = {}
        if cusum_ratio is not None:
            peak = {n: round(float(v), 3) for n, v in zip(names, np.nanmax(cusum_ratio[a:b + 1], 0))
                    if np.isfinite(v)}
            alarm["cusum_contributions"] = peak
            crossed = {n: v for n, v in peak.items() if v >= 1}
        alarm["channels"] = (sorted(crossed, key=lambda n: -crossed[n]) + sorted(
            (n for n in by_field if n not in crossed), key=lambda n: -by_field[n]))[:top]
        alarm["open"] = bool(open_end and b == len(flags) - 1)
        out.append(alarm)
    return out

