"""The online scorer: one run's steps scored as they come (the surprise filter, standardised terms, smoother, the
shift term's EWMA state, threshold), with the history kept for the alarms. Shapes: n steps, O observation columns,
A action columns, F observation fields."""

from __future__ import annotations

import numpy as np

from worldmodel.model.world_model import WorldModel
from .filter import SurpriseFilter, fields_of
from .innovation import CusumTracker
from .attribution import alarms
from .score import Calibration, Smoother, corrected, cusum_terms, innovations, merged, shift_terms, standardised
from .shift import ShiftTracker


class OnlineMonitor:
    """Monitor one run as it arrives: ``extend`` with each new stretch of steps; the history stays for alarms."""

    def __init__(self, model: WorldModel, cal: Calibration, columns, device: str = "cpu"):
        self.cal, self.fields = cal, fields_of(columns)
        if [n for n, _ in self.fields] != list(cal.fields):
            raise ValueError("the calibration was made for other observation fields than this model's")
        self.filter = SurpriseFilter(model, cal.config, device)
        self.smoother = Smoother(cal.config)
        self.shift = None if cal.shift is None else ShiftTracker(cal.shift, cal.config.warmup)
        self.cusum = None if cal.cusum is None else CusumTracker(cal.cusum, cal.config.warmup)
        self.minutes = False  # the plant counts minutes (``clock``): alarms get minutes beside seconds
        self.history: dict[str, list[np.ndarray]] = {k: [] for k in ("t_s", "kl", "score", "smoothed", "shift",
                                                                      "shift_z", "cusum", "cusum_z", "flag", "z",
                                                                      "pred")}

    @property
    def names(self) -> list[str]:
        return [n for n, _ in self.fields]

    def extend(self, obs: np.ndarray, action: np.ndarray, t_s: np.ndarray,
               present: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Score n more steps: obs (n, O), action (n, A), t_s (n,) the recording's times, seconds, present (n, O)
        bool.

        Returns {"t_s", "kl" (n,), "score" (n,) standardised raw score, "smoothed" (n,) the reported score (see
        ``monitor_score.merged``), "shift" (n,) the shift statistic g (NaN without it), "shift_z" (n, F) the fields'
        parts of it, "cusum" (n,) the innovation CUSUM c (NaN without it), "cusum_z" (n, F) each field's largest
        CUSUM over its threshold, "flag" (n,) bool, "z" (n, F + 1) standardised terms, "pred" (n, O) predicted
        observations (physical)}.
        """
        t0 = self.filter.t
        trace = self.filter.extend(obs, action, present)
        x, z = standardised(trace, self.cal, self.fields)
        states = None if self.shift is None else self.shift.states(corrected(trace, self.cal.gain))
        g, shift_z = shift_terms(states, self.cal, len(x))
        c_states = None if self.cusum is None else self.cusum.states(innovations(trace, self.cal))
        c, cusum_z = cusum_terms(c_states, self.cal, len(x))
        s = merged(self.smoother.update(x), g, self.cal, c)
        steps = t0 + np.arange(len(x))
        flag = (s > self.cal.threshold) & (steps >= self.cal.config.warmup)
        out = {"t_s": np.asarray(t_s, dtype=np.float64), "kl": trace.kl, "score": x, "smoothed": s,
               "shift": np.full(len(x), np.nan) if g is None else g, "shift_z": shift_z,
               "cusum": np.full(len(x), np.nan) if c is None else c, "cusum_z": cusum_z, "flag": flag, "z": z,
               "pred": trace.pred}
        for k, v in out.items():
            self.history[k].append(v)
        return out

    def series(self, key: str) -> np.ndarray:
        parts = self.history[key]
        return np.concatenate(parts) if parts else np.zeros(0)

    def alarms(self, open_end: bool = True, top: int = 3) -> list[dict]:
        """The alarm episodes so far (see :func:`alarms`); with ``open_end`` the last one may still be going on."""
        if not self.history["flag"]:
            return []
        c = self.cal.config
        return alarms(self.series("flag"), self.series("smoothed"), self.series("z"), self.names,
                      self.series("t_s"), c.merge_gap, top, open_end,
                      None if self.shift is None else self.series("shift_z"), c.min_duration, self.minutes,
                      None if self.cusum is None else self.series("cusum_z"))
