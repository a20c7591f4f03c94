"""Online monitoring with the world model: the filter, and how surprised it is at each new observation.

At every step t the filter (``model.observe`` with its state carried over, posterior modes) gives

    prior      p(z_t | h_t)          h_t from the previous posterior and a_{t-1}: what the model expects
    posterior  q(z_t | h_t, e_t)     after seeing o_t

and two surprise terms:

    kl_t     KL(q || p), nats, summed over the latent variables
    nll_t,f  -log p(o_t | h_t) of each observation field f (a (topic, field) pair, e.g. /cstr/sensors/T_K):
             K samples z_t^k ~ prior, decoded; per column a Gaussian with the samples' mean and variance plus a
             floor^2, in normalised units (o - obs_mean) / obs_std of the training split, summed over the field

The residual o_t - mean is first corrected by ``innovation_t @ gain``, for data whose readings at t already show
the action decided at t, which h_t has not seen (reactor recordings of format 1.x did, for the coolant; format 2.0
readings are causal and their gain comes out near zero); ``gain`` is the residual's least-squares response to
a_t - a_{t-1} on normal runs.

Scoring, calibration and alarms are in ``worldmodel.monitoring.score``.

Observations that are missing (a channel that stopped) or not finite are filled in with the prior's predictive
mean before the filter sees them, and left out of the score. Shapes: T steps, O observation columns, F fields,
A actions, K samples.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch

from plants.recording import Columns
from worldmodel.model import latent

SMOOTHING = ("ewma", "cusum", "none")
TERMS = ("kl", "nll", "shift", "innovation", "parity")
COMBINE = ("max", "sum")
DEFAULT_PER_DAY = 1.0
"""The monitor's default target: one false alarm episode a day of normal operation."""
DEFAULT_CONFIDENCE = 0.8
"""The default margin's held-out confidence (``MonitorConfig.held_out_confidence``): on three training seeds of the
fault-detection study it lowered the held-out false alarms of the default terms on two (0.60 to 0.36 and 1.91 to
1.3 a day) and left every fault kind's detection share as it was (docs/results.md, "Fault detection")."""


@dataclass(frozen=True)
class MonitorConfig:
    """How surprise is scored, smoothed and thresholded. Stored with the calibration in the checkpoint."""

    samples: int = 16
    """K: prior samples per step for the predictive likelihood."""
    floor: float = 0.02
    """Smallest predictive standard deviation per column, normalised units; calibration raises it per column to
    the residual scale left unexplained by the samples' spread on normal runs."""
    terms: tuple[str, ...] = ("kl", "nll", "shift", "innovation", "parity")
    """Surprise terms: 'kl' (KL(posterior || prior)), 'nll' (predictive -log likelihood), 'shift' (the
    residuals' multivariate EWMA), 'innovation' (each reading's normalised one-step innovation, Page's two-sided
    CUSUM per reading: ``innovation``) and 'parity' (the same CUSUM on the residuals of the relations that tie
    readings to each other at every instant, learned on the calibration runs: ``parity``); 'shift' and the CUSUMs
    have thresholds of their own, set together; any non-empty subset. The default, all five, was the trade-off
    curve's best on the tuning seed (docs/results.md, "Fault detection"): 'innovation' matched or beat the three
    before it on every fault kind with half their held-out false alarms, and 'parity' then found every
    thermocouple bias within 2 minutes (62 % without it, calibrated alike, at 1 a day), the other kinds unchanged."""
    combine: str = "max"
    """How the standardised terms make one score: 'max' (the most surprising field: a fault in one channel is not
    diluted by the others) or 'sum' (their sum over sqrt(n): for faults spread thinly over many channels)."""
    smoothing: str = "ewma"
    """'ewma' (s_t = (1 - alpha) s_{t-1} + alpha x_t), 'cusum' (s_t = max(0, s_{t-1} + x_t - cusum_k)) or 'none'."""
    alpha: float = 0.2
    """EWMA weight of the newest score."""
    cusum_k: float = 0.5
    """CUSUM allowance, in standard deviations of the score."""
    innovation_k: float = 0.5
    """Allowance of the 'innovation' term's CUSUMs, standard deviations of the innovation: quickest for shifts of
    twice it."""
    shift_lambda: float = 0.1
    """EWMA weight of the newest residual in the 'shift' term."""
    shift_components: int = 2
    """Principal directions of a wide field (a spectrum) in which the 'shift' term watches its residuals: those of
    the field's readings on normal runs, as the model predicts them (on the reactor, the concentrations and the
    baseline's offset)."""
    false_alarms_per_day: float | None = None
    """Target alarm episodes (``episodes``) per day of normal operation: the threshold is the lowest above which
    the calibration runs' episodes never occur more often. The default target (1 a day) where neither it nor
    ``false_alarm_rate`` is given; None where ``false_alarm_rate`` is."""
    held_out_confidence: float | None = DEFAULT_CONFIDENCE
    """With a per-day target R: calibrate at the lower rate R' (``episodes.margin_rate``) at which ``held_out_hours``
    of new normal operation hold at most R a day with this probability; None (or 0): calibrate at R itself, as also
    where the calibration runs are too short for any R' to promise it (said in the calibration's false alarms: no
    confidence) and for a per-sample target."""
    held_out_hours: float | None = None
    """The held-out operation the margin is for, hours; None: 200 / R (as the calibration's default)."""
    false_alarm_rate: float | None = None
    """The alternative, per-sample target: share of normal steps flagged; the threshold is the (1 - rate) quantile
    on the calibration runs. None (the default) calibrates in false alarms per day."""
    min_duration: int = 1
    """Steps an alarm episode spans at least (first to last flagged step, after the merge); shorter stretches are
    not alarms. An episode is raised this many steps minus one after its first flagged step."""
    warmup: int = 30
    """Steps after the start of a run that are never flagged (the filter forgets its initial state, the plant its
    initial transient)."""
    merge_gap: int = 10
    """Alarms separated by at most this many unflagged steps are reported as one."""
    seed: int = 0
    """Seed of the prior samples; step t of a run always draws from (seed, t), online or in one pass."""

    def __post_init__(self) -> None:
        if self.samples < 2:
            raise ValueError(f"samples must be >= 2 (a spread needs two), got {self.samples}")
        if not (self.floor > 0 and math.isfinite(self.floor)):
            raise ValueError(f"floor must be a positive number, got {self.floor}")
        if not self.terms or any(t not in TERMS for t in self.terms):
            raise ValueError(f"terms must be a non-empty subset of {TERMS}, got {self.terms}")
        if self.combine not in COMBINE:
            raise ValueError(f"combine must be one of {COMBINE}, got {self.combine!r}")
        if self.smoothing not in SMOOTHING:
            raise ValueError(f"smoothing must be one of {SMOOTHING}, got {self.smoothing!r}")
        if not 0 < self.alpha <= 1:
            raise ValueError(f"alpha must be within (0, 1], got {self.alpha}")
        if not 0 < self.shift_lambda <= 1:
            raise ValueError(f"shift_lambda must be within (0, 1], got {self.shift_lambda}")
        if self.shift_components < 1:
            raise ValueError(f"shift_components must be >= 1, got {self.shift_components}")
        if self.false_alarm_rate is None and self.false_alarms_per_day is None:
            object.__setattr__(self, "false_alarms_per_day", DEFAULT_PER_DAY)
        if self.false_alarm_rate is not None and self.false_alarms_per_day is not None:
            raise ValueError("give a false-alarm rate per sample or false alarms per day, not both")
        if self.false_alarm_rate is not None and not 0 < self.false_alarm_rate < 1:
            raise ValueError(f"the false-alarm rate must be within (0, 1), got {self.false_alarm_rate}")
        if self.false_alarms_per_day is not None and not (0 < self.false_alarms_per_day < math.inf):
            raise ValueError(f"false alarms per day must be a positive number, got {self.false_alarms_per_day}")
        if self.held_out_confidence is not None:
            if not 0 <= self.held_out_confidence < 1:
                raise ValueError(f"the held-out confidence must be within [0, 1), got {self.held_out_confidence}")
            if self.held_out_confidence == 0 or self.false_alarms_per_day is None:  # off; a per-day margin only
                object.__setattr__(self, "held_out_confidence", None)
        if self.held_out_hours is not None and not (0 < self.held_out_hours < math.inf):
            raise ValueError(f"held-out hours must be a positive number, got {self.held_out_hours}")
        if self.min_duration < 1:
            raise ValueError(f"min_duration must be >= 1 step, got {self.min_duration}")
        if self.warmup < 0 or self.merge_gap < 0 or self.cusum_k < 0 or not self.innovation_k >= 0:
            raise ValueError("warmup, merge_gap, cusum_k and innovation_k must be >= 0")

    def margin_hours(self) -> float:
        """The held-out hours of the margin: ``held_out_hours``, else 200 / R."""
        return self.held_out_hours or 200.0 / self.false_alarms_per_day

    @property
    def per_day(self) -> bool:
        """Calibrated in false alarms per day (else per sample)."""
        return self.false_alarms_per_day is not None

    def to_dict(self) -> dict:
        return {**asdict(self), "terms": list(self.terms)}

    @classmethod
    def from_dict(cls, d: dict) -> "MonitorConfig":
        return cls(**{**d, "terms": tuple(d["terms"])})


def fields_of(columns) -> list[tuple[str, slice]]:
    """(name "topic/field", column slice) of every observation field, from :class:`plants.recording.Columns` or a
    checkpoint's (topic, field, size)."""
    return Columns.of(columns).fields()


@dataclass
class Trace:
    """What the filter saw at each of T steps (numpy float64): the raw material of every score."""

    kl: np.ndarray
    """(T,) KL(posterior || prior), nats."""
    resid: np.ndarray
    """(T, O) normalised observation minus the prior samples' mean; NaN where the observation was missing."""
    spread: np.ndarray
    """(T, O) variance of the prior samples' predictions, normalised units squared."""
    pred: np.ndarray
    """(T, O) the prior samples' mean prediction, physical units."""
    innovation: np.ndarray
    """(T, A) a_t - a_{t-1} in normalised units (0 at t = 0): the action decided at t, which o_t's prediction could
    not see (h_t saw a_{t-1}) but which readings of the applied input at t already show."""
    recon: np.ndarray
    """(T, O) normalised observation minus its reconstruction from the posterior (after seeing o_t): how far o_t
    lies from what the model can represent at all (NaN where the observation was missing)."""
    obs: np.ndarray | None = None
    """(T, O) the readings themselves, physical units (NaN where missing): what the 'parity' term checks against
    each other (``parity``); None where a trace was made without them."""

    def __len__(self) -> int:
        return len(self.kl)

    @staticmethod
    def cat(traces: list["Trace"]) -> "Trace":
        obs = None if any(t.obs is None for t in traces) else np.concatenate([t.obs for t in traces])
        return Trace(*(np.concatenate([getattr(t, k) for t in traces])
                       for k in ("kl", "resid", "spread", "pred", "innovation", "recon")), obs)


class SurpriseFilter:
    """The exact online filter of one run: feed steps in chunks of any size, get the same trace as one pass."""

    def __init__(self, model, cfg: MonitorConfig, device: str = "cpu"):
        self.model, self.cfg, self.device = model, cfg, device
        self.state: dict | None = None
        self.t = 0
        self.last_action: torch.Tensor | None = None  # a_{t-1}, physical units (1, A)

    def _tensor(self, x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, dtype=np.float32), device=self.device)

    @torch.no_grad()
    def extend(self, obs: np.ndarray, action: np.ndarray, present: np.ndarray | None = None) -> Trace:
        """Filter n more steps: obs (n, O) physical, action (n, A) finite, present (n, O) bool (None: all).

        Stretches where everything is present are observed in one call; a step with missing or non-finite
        readings is filled in from the prior's predictive mean first.
        """
        obs = np.asarray(obs, dtype=np.float64)
        ok = np.isfinite(obs) if present is None else (np.asarray(present, dtype=bool) & np.isfinite(obs))
        full = ok.all(1)
        out, i, n = [], 0, len(obs)
        while i < n:
            j = i
            while j < n and full[j] == full[i]:
                j += 1
            if full[i]:
                out.append(self._observe(obs[i:j], action[i:j]))
            else:
                out += [self._fill_and_observe(obs[k], action[k], ok[k]) for k in range(i, j)]
            i = j
        return Trace.cat(out) if out else Trace(np.zeros(0), *(np.zeros((0, obs.shape[1])),) * 3,
                                                np.zeros((0, np.shape(action)[1])), np.zeros((0, obs.shape[1])),
                                                np.zeros((0, obs.shape[1])))

    def _observe(self, obs: np.ndarray, action: np.ndarray, given: tuple | None = None) -> Trace:
        m = self.model
        o, a = self._tensor(obs)[None], self._tensor(action)[None]
        first = torch.zeros(o.shape[:2], dtype=torch.bool, device=self.device)
        first[0, 0] = self.t == 0
        res = m.observe(o, a, first, state=self.state, mode=True)
        if given is None:
            a_prev = None if res["a_prev"] is None else res["a_prev"][0]
            forecast = res["forecast"][0] if "forecast" in res else None
            mean, var = predictive(m, res["post"]["h"][0], res["prior"][0], self.cfg.samples, self.cfg.seed, self.t,
                                   a_prev, forecast)
        else:
            mean, var = given
        a_norm = m.norm_action(a[0])
        before = a_norm[:1] if self.last_action is None else m.norm_action(self.last_action)
        innovation = (a_norm - torch.cat([before, a_norm[:-1]])).double().cpu().numpy()
        self.state, self.last_action, self.t = res["state"], a[:, -1], self.t + len(obs)
        resid = (m.norm_obs(o[0]) - mean).double().cpu().numpy()
        pred = (mean * m.obs_std + m.obs_mean).double().cpu().numpy()
        recon = (m.norm_obs(o[0]) - m.norm_obs(res["pred"][0])).double().cpu().numpy()
        return Trace(res["kl"][0].double().cpu().numpy(), resid, var.double().cpu().numpy(), pred, innovation, recon,
                     np.array(obs, np.float64))

    def _fill_and_observe(self, obs: np.ndarray, action: np.ndarray, ok: np.ndarray) -> Trace:
        """One step with some readings missing: predict o_t from the prior, fill the gaps, then observe."""
        m = self.model
        if self.state is None:  # nothing to predict from yet: the training mean
            given = None
            filled = np.where(ok, obs, m.obs_mean.double().cpu().numpy())
        else:
            img = m.imagine(self.state, self.last_action[:, None], samples=1, mode=True)
            h = img["h"][0, :, 0]  # (1, D): h_t from h_{t-1}, z_{t-1}, a_{t-1}
            anchored = m.design == "anchored"
            a_prev = m.norm_action(self.last_action) if anchored or m.cfg.decoder_action else None
            given = predictive(m, h, m.prior(h), self.cfg.samples, self.cfg.seed, self.t, a_prev,
                               img["obs"][0, :, 0] if anchored else None)
            guess = (given[0] * m.obs_std + m.obs_mean)[0].double().cpu().numpy()
            filled = np.where(ok, obs, guess)
        tr = self._observe(filled[None], action[None], given)
        tr.resid[0, ~ok] = np.nan
        tr.recon[0, ~ok] = np.nan
        tr.obs[0, ~ok] = np.nan
        return tr


def _step_generator(seed: int, t: int, device: str) -> torch.Generator:
    g = torch.Generator(device=device)
    g.manual_seed((seed * 0x9E3779B97F4A7C15 + t) % (1 << 63))
    return g


def prior_samples(model, prior: torch.Tensor, samples: int, seed: int, t0: int) -> torch.Tensor:
    """K samples z (K, n, Z) from prior parameters (n, P) of steps t0 .. t0+n-1; step t draws from (seed, t).

    The distribution and the sampling are the model's (model/latent.py); only the random numbers differ: K per
    step, from that step's own generator."""
    cfg, dev = model.cfg, prior.device
    n, K = prior.shape[0], samples
    if cfg.stochastic == "none":
        return torch.tanh(prior).expand(K, n, -1)
    if cfg.stochastic == "gaussian":
        mean, std = latent.gaussian(prior)
        eps = torch.stack([torch.randn(K, mean.shape[-1], generator=_step_generator(seed, t0 + i, dev.type),
                                       device=dev) for i in range(n)], 1)
        return mean + std * eps
    probs = latent.categorical_probs(prior, cfg.stoch, cfg.classes, cfg.unimix)[1]  # (n, S, C) with unimix
    S, C = probs.shape[-2:]
    u = torch.stack([latent.uniforms((K, S), probs, _step_generator(seed, t0 + i, dev.type))
                     for i in range(n)], 1)  # (K, n, S, 1)
    rows = latent.sample_index(probs.expand(K, n, S, C), u) + latent.class_offsets(S, C, dev)  # (K, n, S)
    return latent.one_hot(rows, S * C, probs)


def predictive(model, h: torch.Tensor, prior: torch.Tensor, samples: int, seed: int, t0: int,
               a_prev: torch.Tensor | None = None, forecast: torch.Tensor | None = None):
    """Mean and variance (n, O), normalised units, of o_t before it was seen at h (n, D), prior (n, P), from K prior
    samples (``model.prior_predictive``); a_prev (n, A): the normalised previous actions, for a model that reads
    them; forecast (n, O): the anchored design's one-step forecast, physical."""
    z = prior_samples(model, prior, samples, seed, t0)
    return model.prior_predictive(h, a_prev, z, forecast)


@torch.no_grad()
def trace_run(model, obs: np.ndarray, action: np.ndarray, cfg: MonitorConfig, device: str = "cpu",
              present: np.ndarray | None = None) -> Trace:
    """The trace of a whole run in one pass: obs (T, O), action (T, A)."""
    return SurpriseFilter(model, cfg, device).extend(obs, action, present)
