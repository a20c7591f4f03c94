"""The monitor's scores and their calibration on normal runs (the filter and its trace: ``filter``; an alarm's
record: ``attribution``).

Calibration on normal runs standardises every term (median, robust scale), combines them into one score x_t (their
maximum, or their sum over sqrt(n); standardised again) and smooths it (EWMA, or a one-sided CUSUM). A third term,
'shift', watches the mean of the residuals instead: g_t, their multivariate EWMA whitened on normal runs (see
``shift``), for offsets smaller than the model's per-step error that persist (a sensor bias the controller hides,
a drift, fouling). A fourth, 'innovation', tests each reading's normalised one-step innovation sequentially: c_t,
the largest of Page's two-sided CUSUMs per reading (``innovation``). A step is flagged where the smoothed score
passes its threshold or g_t or c_t passes its own; the thresholds are the (1 - q) quantiles of their statistics on
the calibration runs, q chosen so that the share of those runs' steps flagged by any is the target false-alarm
rate. The score reported and plotted is the smoothed score, raised to g_t and c_t mapped onto its scale where that
is higher: max(s_t, threshold + (g_t - g_threshold) k_g, threshold + (c_t - c_threshold) k_c), k the ratios of
their robust scales, so that one threshold line stands for all. An alarm is a stretch of flagged
steps (gaps of up to ``merge_gap`` steps joined) that spans at least ``min_duration`` steps: an alarm episode
(``episodes``); the readings that raised it are named in its record (``attribution``).

Two targets: false alarms per day (the default), where each of the d statistics gets a d-th of the target, its
threshold from the exponential tail of its hourly maxima on the calibration runs, or, for a target too large to
need a tail, the thresholds' common quantile level is the lowest at which the calibration runs' alarm episodes,
per hour of their operation, never exceed it (``tail.calibrate_tail``); or a per-sample false-alarm rate, where it
is the share of steps flagged. A fifth term, 'parity', runs the innovation term's CUSUM on the residuals of the
relations between the readings at an instant (``parity``), features of the same CUSUM model.

Shapes: T steps, O observation columns, F fields, A actions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import episodes as E
from . import innovation as I
from . import parity as Par
from . import shift as S
from . import tail as Tail
from .filter import MonitorConfig, Trace, fields_of
from .robust import robust_center_scale
from .threshold import threshold

CALIBRATION_VERSION = 4
"""Stored with every calibration; another version is not used (the monitor calibrates again)."""


@dataclass
class Calibration:
    """Per-column floors, the standardisation of every term and of the score, and the threshold."""

    config: MonitorConfig
    fields: list[str]
    floor: np.ndarray
    """(O,) predictive standard-deviation floor, normalised units."""
    gain: np.ndarray
    """(A, O) least-squares response of the residual to the action innovation on normal runs: the part of
    o_t that the action decided at t explains (near zero where the readings are causal)."""
    term_mean: np.ndarray
    """(F + 1,) centre (median) of each field's nll, then of kl, on the calibration runs."""
    term_std: np.ndarray
    """(F + 1,) their robust scale (1.4826 x median absolute deviation)."""
    score_mean: float
    score_std: float
    threshold: float
    """Threshold of the smoothed score."""
    achieved_rate: float
    """Share of calibration steps above the threshold (at most the target)."""
    runs: list[str] = field(default_factory=list)
    steps: int = 0
    shift: S.ShiftModel | None = None
    """The 'shift' term's model (None without that term)."""
    shift_threshold: float = math.inf
    """Threshold of g_t."""
    shift_gain: float = 1.0
    """k: g_t's excess over its threshold times k lifts the reported score (robust scale ratio)."""
    cusum: I.CusumModel | None = None
    """The CUSUM model of the 'innovation' and 'parity' terms (None without both): its features are the
    innovations' (``innovation``), then the parity residuals' (``parity``)."""
    parity: Par.ParityModel | None = None
    """The 'parity' term's relations among the readings (None without that term or where the traces lack their
    readings; of length 0 where the normal runs show none)."""
    cusum_threshold: float = math.inf
    """Threshold of its statistic c_t."""
    cusum_gain: float = 1.0
    """c_t's excess over its threshold times this lifts the reported score (robust scale ratio)."""
    false_alarms: E.FalseAlarms | None = None
    """What the threshold rests on (alarm episodes on the calibration runs, hours of their normal operation, the
    achieved rate per day with its interval, the target, whether that is enough); None where the runs' clock was
    not given."""

    def to_dict(self) -> dict:
        return {"version": CALIBRATION_VERSION, "config": self.config.to_dict(), "fields": list(self.fields),
                "floor": self.floor.tolist(),
                "gain": self.gain.tolist(),
                "term_mean": self.term_mean.tolist(), "term_std": self.term_std.tolist(),
                "score_mean": self.score_mean, "score_std": self.score_std, "threshold": self.threshold,
                "achieved_rate": self.achieved_rate, "runs": list(self.runs), "steps": self.steps,
                "shift": None if self.shift is None else self.shift.to_dict(),
                "shift_threshold": None if self.shift is None else self.shift_threshold,
                "shift_gain": self.shift_gain,
                "cusum": None if self.cusum is None else self.cusum.to_dict(),
                "cusum_threshold": None if self.cusum is None else self.cusum_threshold,
                "cusum_gain": self.cusum_gain,
                "parity": None if self.parity is None else self.parity.to_dict(),
                "false_alarms": {} if self.false_alarms is None else self.false_alarms.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> "Calibration":
        """Inverse of ``to_dict``; ValueError for another calibration version."""
        if d.get("version") != CALIBRATION_VERSION:
            raise ValueError(f"its monitor calibration is of version {d.get('version')}, made by an older monitor "
                             f"(this one makes version {CALIBRATION_VERSION}: false alarms per day)")
        return cls(config=MonitorConfig.from_dict(d["config"]), fields=list(d["fields"]), floor=np.asarray(d["floor"]),
                   gain=np.asarray(d["gain"]).reshape(-1, len(d["floor"])), term_mean=np.asarray(d["term_mean"]),
                   term_std=np.asarray(d["term_std"]), score_mean=float(d["score_mean"]),
                   score_std=float(d["score_std"]), threshold=float(d["threshold"]),
                   achieved_rate=float(d["achieved_rate"]), runs=list(d["runs"]), steps=int(d["steps"]),
                   shift=None if d["shift"] is None else S.ShiftModel.from_dict(d["shift"]),
                   shift_threshold=math.inf if d["shift_threshold"] is None else float(d["shift_threshold"]),
                   shift_gain=float(d["shift_gain"]),
                   cusum=None if d.get("cusum") is None else I.CusumModel.from_dict(d["cusum"]),
                   cusum_threshold=math.inf if d.get("cusum_threshold") is None else float(d["cusum_threshold"]),
                   cusum_gain=float(d.get("cusum_gain", 1.0)),
                   parity=None if d.get("parity") is None else Par.ParityModel.from_dict(d["parity"]),
                   false_alarms=E.FalseAlarms.from_dict(d.get("false_alarms")))


def corrected(trace: Trace, gain: np.ndarray | None) -> np.ndarray:
    """(T, O) residual minus the part the action innovation explains: resid - innovation @ gain."""
    return trace.resid if gain is None else trace.resid - trace.innovation @ gain


def field_nll(trace: Trace, floor: np.ndarray, fields: list[tuple[str, slice]],
              gain: np.ndarray | None = None) -> np.ndarray:
    """(T, F) Gaussian -log likelihood of each field (of the residual corrected with ``gain``); a field with
    missing columns is scaled up to its size, NaN when all its columns are missing."""
    var = trace.spread + floor ** 2
    nll = 0.5 * (np.log(2 * np.pi * var) + corrected(trace, gain) ** 2 / var)
    out = np.empty((len(trace), len(fields)))
    for j, (_, cols) in enumerate(fields):
        part = nll[:, cols]
        have = np.isfinite(part).sum(1)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[:, j] = np.where(have > 0, np.nansum(part, 1) * part.shape[1] / np.maximum(have, 1), np.nan)
    return out


def terms(trace: Trace, cal: Calibration, fields: list[tuple[str, slice]]) -> np.ndarray:
    """(T, F + 1) standardised surprise: every field's nll, then kl (NaN for absent fields or unused terms)."""
    raw = np.concatenate([field_nll(trace, cal.floor, fields, cal.gain), trace.kl[:, None]], 1)
    z = (raw - cal.term_mean) / cal.term_std
    if "nll" not in cal.config.terms:
        z[:, :-1] = np.nan
    if "kl" not in cal.config.terms:
        z[:, -1] = np.nan
    return z


def combine(z: np.ndarray, how: str = "max") -> np.ndarray:
    """(T,) raw score from standardised terms (T, n) (NaN: not available): their maximum, or their sum over
    sqrt(their number)."""
    ok = np.isfinite(z)
    if how == "max":
        return np.where(ok.any(1), np.max(np.where(ok, z, -np.inf), 1), 0.0)
    return np.where(ok, z, 0.0).sum(1) / np.sqrt(np.maximum(ok.sum(1), 1))


class Smoother:
    """EWMA or CUSUM of a standardised score, carried across calls; the first ``warmup`` steps are skipped."""

    def __init__(self, cfg: MonitorConfig):
        self.cfg, self.s, self.t = cfg, 0.0, 0

    def update(self, x: np.ndarray) -> np.ndarray:
        out = np.empty(len(x))
        c = self.cfg
        for i, v in enumerate(np.asarray(x, dtype=np.float64)):
            if self.t < c.warmup:
                self.s = 0.0
            elif c.smoothing == "ewma":
                self.s = (1 - c.alpha) * self.s + c.alpha * v
            elif c.smoothing == "cusum":
                self.s = max(0.0, self.s + v - c.cusum_k)
            else:
                self.s = v
            out[i] = self.s
            self.t += 1
        return out


def smooth(x: np.ndarray, cfg: MonitorConfig) -> np.ndarray:
    """The smoothed score (T,) of one run's raw scores (T,)."""
    return Smoother(cfg).update(x)


def _surprise_terms(cfg: MonitorConfig) -> bool:
    return "kl" in cfg.terms or "nll" in cfg.terms


def merged(smoothed: np.ndarray, g: np.ndarray | None, cal: Calibration, c: np.ndarray | None = None) -> np.ndarray:
    """The reported score (T,): the smoothed score s (with the surprise terms), raised to threshold + (g -
    g_threshold) k_g and threshold + (c - c_threshold) k_c where those are higher (g: the shift statistic, c: the
    innovation CUSUM, None without them). It passes the threshold exactly where s, g or c passes its own."""
    parts = [smoothed] if _surprise_terms(cal.config) else []
    if cal.shift is not None and g is not None:
        parts.append(cal.threshold + (g - cal.shift_threshold) * cal.shift_gain)
    if cal.cusum is not None and c is not None:
        parts.append(cal.threshold + (c - cal.cusum_threshold) * cal.cusum_gain)
    return np.maximum.reduce(parts) if parts else smoothed


def innovations(trace: Trace, cal: Calibration) -> np.ndarray:
    """(T, O) each column's normalised one-step innovation: the corrected residual over sqrt(spread + floor^2);
    with the 'parity' term (T, O + m), the m standardised parity residuals of the trace's readings after them: the
    input of the CUSUM model."""
    nu = I.normalised(corrected(trace, cal.gain), trace.spread, cal.floor)
    if cal.parity is None or not len(cal.parity):
        return nu
    if trace.obs is None:
        raise ValueError("the 'parity' term needs the readings in the trace (Trace.obs)")
    return np.concatenate([nu, cal.parity.residuals(trace.obs)], 1)


def cusum_terms(states: np.ndarray | None, cal: Calibration, n: int) -> tuple[np.ndarray | None, np.ndarray]:
    """(c (n,) or None, each field's largest CUSUM over its threshold (n, F), NaN without the innovation term) from
    the CUSUM states (n, d) (``innovation.CusumTracker.states``)."""
    if states is None:
        return None, np.full((n, len(cal.fields)), np.nan)
    return (states / cal.cusum.h).max(1), cal.cusum.field_scores(states, len(cal.fields))


def shift_terms(states: np.ndarray | None, cal: Calibration, n: int) -> tuple[np.ndarray | None, np.ndarray]:
    """(g (n,) or None, the fields' parts of it (n, F), NaN without the shift term) from EWMA states (n, d)."""
    if states is None:
        return None, np.full((n, len(cal.fields)), np.nan)
    return cal.shift.statistic(states), cal.shift.field_scores(states, len(cal.fields))


def score_run(trace: Trace, cal: Calibration, fields) -> dict[str, np.ndarray]:
    """One whole run's {"score" x (T,), "z" (T, F + 1), "smoothed" (T,) the reported score, "shift" g (T,) (NaN
    without that term), "shift_z" (T, F) the fields' parts of it}: what ``online.OnlineMonitor``
    gives step by step."""
    x, z = standardised(trace, cal, fields)
    states = None if cal.shift is None else \
        S.ShiftTracker(cal.shift, cal.config.warmup).states(corrected(trace, cal.gain))
    g, shift_z = shift_terms(states, cal, len(x))
    c_states = None if cal.cusum is None else \
        I.CusumTracker(cal.cusum, cal.config.warmup).states(innovations(trace, cal))
    c, cusum_z = cusum_terms(c_states, cal, len(x))
    return {"score": x, "z": z, "smoothed": merged(smooth(x, cal.config), g, cal, c),
            "shift": np.full(len(x), np.nan) if g is None else g, "shift_z": shift_z,
            "cusum": np.full(len(x), np.nan) if c is None else c, "cusum_z": cusum_z}


def _joint_rate(pooled: list[np.ndarray], rate: float) -> float:
    """The largest q (<= rate) at which the steps over any statistic's (1 - q) quantile (each pooled over the
    calibration steps, all of one length) are at most ``rate``."""
    def union(q: float) -> float:
        over = np.zeros(len(pooled[0]), bool)
        for x in pooled:
            over |= x > threshold([x], q)
        return float(np.mean(over))

    lo, hi = 0.0, rate
    if union(hi) <= rate:
        return hi
    for _ in range(40):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if union(mid) <= rate else (lo, mid)
    return lo


def standardised(trace: Trace, cal: Calibration, fields) -> tuple[np.ndarray, np.ndarray]:
    """(score x (T,), terms z (T, F + 1)): the raw score standardised with the calibration's mean and std."""
    z = terms(trace, cal, fields)
    return (combine(z, cal.config.combine) - cal.score_mean) / cal.score_std, z


def action_gain(innovation: np.ndarray, resid: np.ndarray, ridge: float = 1e-6) -> np.ndarray:
    """(A, O) least squares resid (N, O) ~ innovation (N, A) @ gain, with a small ridge (zero without innovation)."""
    gram = innovation.T @ innovation
    if not np.trace(gram) > 0:
        return np.zeros((innovation.shape[1], resid.shape[1]))
    return np.linalg.solve(gram + ridge * np.trace(gram) * np.eye(len(gram)), innovation.T @ resid)


def fit_calibration(traces: list[Trace], columns, cfg: MonitorConfig, runs: list[str] | None = None,
              hours: list[float] | None = None) -> Calibration:
    """Fit floors, standardisation and threshold on the traces of normal runs (``trace_run`` of each).

    gain: the residual's least-squares response to the action innovation; floor_c^2 = max(cfg.floor^2, sigma_c^2 -
    median spread_c) with sigma_c the robust scale of the corrected residual;
    every term and the combined score are standardised by their median and robust scale. With the 'shift' term,
    its model is fitted on the same steps' corrected residuals; with the 'innovation' term, its CUSUM model on their
    normalised innovations (``innovations``); with the 'parity' term, the relations among the runs' readings
    (``parity.fit``; none where the traces were made without them), their residuals more features of the CUSUM
    model. The thresholds (of the smoothed score, of
    the shift statistic, of each CUSUM feature, each where its terms are used): for a target in false alarms per
    day ``tail.calibrate_tail``; for a per-sample rate, at the one quantile level at which the share of steps over
    any is that rate (``_joint_rate``). hours: each run's hours of normal operation
    after the warm-up (``episodes.operation_hours``); required for a per-day target.
    """
    fields = fields_of(columns)
    if not traces:
        raise ValueError("calibration needs at least one normal run")
    if hours is not None and len(hours) != len(traces):
        raise ValueError("hours: one value per calibration run")
    if cfg.per_day and hours is None:
        raise ValueError("a target in false alarms per day needs the calibration runs' hours of operation")
    w = cfg.warmup
    keep = [i for i, t in enumerate(traces) if len(t) > w]
    body = [traces[i] for i in keep]
    if not body:
        raise ValueError(f"calibration runs must be longer than the warm-up ({w} steps)")
    resid = np.concatenate([t.resid[w:] for t in body])
    innovation = np.concatenate([t.innovation[w:] for t in body])
    ok = np.isfinite(resid).all(1)
    gain = action_gain(innovation[ok], resid[ok])
    spread = np.concatenate([t.spread[w:] for t in body])
    _, sigma = robust_center_scale(resid - innovation @ gain)
    unexplained = sigma ** 2 - np.nanmedian(spread, 0)
    floor = np.sqrt(np.maximum(cfg.floor ** 2, np.nan_to_num(unexplained, nan=cfg.floor ** 2)))
    cal = Calibration(config=cfg, fields=[n for n, _ in fields], floor=floor, gain=gain,
                      term_mean=np.zeros(len(fields) + 1), term_std=np.ones(len(fields) + 1), score_mean=0.0,
                      score_std=1.0, threshold=math.inf, achieved_rate=0.0, runs=list(runs or []),
                      steps=int(sum(len(t) - w for t in body)))
    raw = np.concatenate([np.concatenate([field_nll(t, floor, fields, gain), t.kl[:, None]], 1)[w:] for t in body])
    cal.term_mean, cal.term_std = robust_center_scale(raw)
    x = np.concatenate([combine(terms(t, cal, fields), cfg.combine)[w:] for t in body])
    center, scale = robust_center_scale(x)
    cal.score_mean, cal.score_std = float(center), float(scale)
    s_runs = [smooth(standardised(t, cal, fields)[0], cfg) for t in body]
    both, g_runs, c_feats = _surprise_terms(cfg), None, []
    if "shift" in cfg.terms:
        resids = [corrected(t, gain) for t in body]
        cal.shift = S.fit(resids, fields, cfg.shift_lambda, cfg.shift_components, w, [t.pred for t in body])
        g_runs = [S.statistic(cal.shift, r, w) for r in resids]
    cusum_used = {"innovation", "parity"} & set(cfg.terms)
    nus = [innovations(t, cal) for t in body] if cusum_used else []  # the CUSUM's input, before parity
    if "innovation" in cfg.terms:
        cal.cusum = I.fit(nus, fields, cfg.innovation_k, cfg.shift_components, w, [t.pred for t in body])
    if "parity" in cfg.terms and all(t.obs is not None for t in body):  # traces made without their readings: off
        cal.parity = Par.fit([t.obs for t in body], fields, w)
        if len(cal.parity):
            extra = [cal.parity.residuals(t.obs) for t in body]
            cal.cusum = I.with_features(cal.cusum, extra, cal.parity.field, len(floor), cfg.innovation_k, w,
                                        cal.parity.input_fields())
            nus = [np.concatenate([nu, r], 1) for nu, r in zip(nus, extra)]  # what ``innovations`` now gives
    if cal.cusum is not None:
        per_run = [I.feature_statistics(cal.cusum, nu, w) for nu in nus]
        c_feats = [[f[j] for f in per_run] for j in range(len(cal.cusum.center))]  # per feature, per run
    seq = ([g_runs] if g_runs is not None else []) + c_feats  # the statistics with thresholds of their own
    with_s = both or not seq
    stats = ([s_runs] if with_s else []) + seq
    pooled = [np.concatenate([r[w:] for r in st]) for st in stats]
    total = None if hours is None else float(sum(hours[i] for i in keep))
    margin = None
    if cfg.per_day:
        rate = cfg.false_alarms_per_day
        if cfg.held_out_confidence is not None:
            try:
                rate = E.margin_rate(rate, cfg.held_out_confidence, total, cfg.margin_hours())
                margin = (rate, cfg.held_out_confidence, cfg.margin_hours())
            except E.MarginError:  # too few calibration hours to promise it: at the target itself, no confidence
                pass
        thresholds = Tail.calibrate_tail(stats, total, rate, w, cfg.merge_gap, cfg.min_duration)["thresholds"]
    else:
        q = _joint_rate(pooled, cfg.false_alarm_rate) if len(stats) > 1 else cfg.false_alarm_rate
        thresholds = [threshold([x], q) for x in pooled]
    # every statistic at one quantile level; the reported score's threshold is the smoothed score's, or the first
    # sequential statistic's, and the others are lifted onto its scale
    given = iter(thresholds)
    reference = []  # (its threshold, its pooled values)
    if with_s:
        reference.append((next(given), pooled[0]))
    if g_runs is not None:
        cal.shift_threshold = next(given)
        g_pooled = np.concatenate([r[w:] for r in g_runs])
        reference.append((cal.shift_threshold, g_pooled))
    if c_feats:
        cal.cusum.threshold = np.maximum(np.asarray([next(given) for _ in c_feats], np.float64), 1e-9)
        cal.cusum_threshold = 1.0  # c = max_j S_j / h_j passes 1 where a feature passes its own threshold
        c_pooled = np.concatenate([I.statistic(cal.cusum, nu, w)[w:] for nu in nus])
        reference.append((1.0, c_pooled))
    cal.threshold, ref = reference[0]
    scale = robust_center_scale(ref)[1]
    if g_runs is not None:
        cal.shift_gain = float(scale / robust_center_scale(g_pooled)[1])
    if c_feats:
        cal.cusum_gain = float(scale / robust_center_scale(c_pooled)[1])
    flags = [E.flagged_any([st[i] for st in stats], thresholds, w) for i in range(len(body))]
    cal.achieved_rate = float(np.concatenate([f[w:] for f in flags]).mean())
    if total is not None:
        count = sum(len(E.episodes(f, cfg.merge_gap, cfg.min_duration)) for f in flags)
        cal.false_alarms = E.FalseAlarms.of(count, total, cfg.false_alarms_per_day, margin=margin)
    return cal
