"""Rollouts for inspection: filter a whole run, re-anchor forecasts every few steps, measure surprise.

For one run of T steps (real values straight from the MCAP columns, physical units):

    filter       q(z_t | h_t, e_t) over all steps (posterior mode, so the filtered state is deterministic),
                 keeping the dynamics state after every anchor; pred (T, O) the posterior reconstruction, kl (T,)
                 KL(posterior || prior) summed over the latent variables, kl_terms (T, S) per variable
    anchors      a_n = C - 1 + n R  (a_n <= T - 2): observe steps 0..a_n, then imagine a_n + 1 .. a_n + H under
                 the recorded actions a_{a_n} .. a_{a_n + H - 1} (worldmodel/evaluation/openloop.py's alignment);
                 step a_n of the forecast is the reconstruction pred[a_n], so a forecast covers a_n .. a_n + H
    samples      K prior trajectories per anchor, anchors in groups of 64 whose states are imagined in one batch
                 after torch.manual_seed(SeedSequence([seed, group])): the same seed gives the same values
    summaries    quantiles (Q, N, H + 1, O), mean and variance (N, H + 1, O) over the K samples

:func:`run_rollouts` draws recorded runs so, with a KL alarm threshold (:func:`validation_threshold`).
Counterfactuals are worldmodel/rerun/whatif.py. Pure torch / numpy; the Rerun side is worldmodel/rerun/writer.py.
Shapes: T steps, O observation columns, A action size, N anchors, K samples.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from plants.recording import Columns
from worldmodel.errors import DataError
from worldmodel.model.latent import kl_per_variable
from worldmodel.monitoring.threshold import threshold


@dataclass(frozen=True)
class RolloutConfig:
    context: int = 16
    """C: steps observed before the first forecast (the first anchor is step C - 1)."""
    every: int = 10
    """R: steps between anchors; at most the horizon, so every step after the first anchor has a forecast."""
    horizon: int = 20
    """H: imagined steps per forecast."""
    samples: int = 16
    """K: imagined trajectories per anchor."""
    quantiles: tuple[float, ...] = (0.1, 0.5, 0.9)
    """Lower band edge, median, upper band edge."""
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("context", "every", "horizon", "samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.every > self.horizon:
            raise ValueError(f"the re-anchoring interval ({self.every}) must not exceed the horizon ({self.horizon})")
        if len(self.quantiles) != 3 or not 0 <= self.quantiles[0] < self.quantiles[1] < self.quantiles[2] <= 1:
            raise ValueError("quantiles must be three increasing numbers within 0-1 (low, median, high)")


@dataclass
class Forecast:
    anchors: np.ndarray
    """(N,) int: the step each forecast starts from."""
    quantiles: np.ndarray
    """(Q, N, H + 1, O) float32, physical units; [:, n, j] is step anchors[n] + j."""
    mean: np.ndarray
    """(N, H + 1, O) float32."""
    var: np.ndarray
    """(N, H + 1, O) float32, over the K samples (ddof 0)."""
    steps: int
    """T: steps of the run; entries past step T - 1 are padding (imagined under the last action held)."""

    def latest(self, which: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """The newest forecast of every step: (values (T, O) with NaN before the first anchor, horizon (T,) int)."""
        T, a = self.steps, self.anchors
        s = np.arange(T)
        n = np.clip(np.searchsorted(a, s, side="right") - 1, 0, len(a) - 1)
        j = s - a[n]
        ok = j >= 0
        out = np.full((T, self.quantiles.shape[-1]), np.nan, np.float32)
        out[ok] = self.quantiles[which, n[ok], j[ok]]
        return out, np.where(ok, j, -1)


@dataclass
class RunRollout:
    """Everything the writer draws for one run."""

    name: str
    plant: str
    t_ns: np.ndarray
    """(T,) int64 simulated time since the run's start, ns."""
    columns: Columns
    """The observation fields, in column order."""
    units: dict[tuple[str, str], str]
    real: np.ndarray
    """(T, O) float64: the recorded values, straight from the MCAP columns."""
    pred: np.ndarray
    """(T, O) float32: the posterior reconstruction."""
    kl: np.ndarray
    """(T,) float32 nats: KL(posterior || prior) summed over the latent variables."""
    kl_terms: np.ndarray
    """(T, S) float32 nats: the same per latent variable (categorical or dimension)."""
    forecast: Forecast
    events: list[dict] = field(default_factory=list)
    """{"label", "kind", "start", "end"} (steps, inclusive): ground truth from /events."""
    bodies: dict | None = None
    """MuJoCo plants: {"geoms", "names", "real_xpos", "real_xquat", "ghost_xpos", "ghost_xquat" or None}."""
    threshold: float | None = None
    """The KL alarm threshold, nats, and where it came from."""
    threshold_source: str = ""
    notes: list[str] = field(default_factory=list)
    sample_period_s: float = field(kw_only=True)
    """The run's sample period, seconds (``Recording.sample_period_s``)."""


def run_arrays(rec, describe: dict) -> tuple[np.ndarray, np.ndarray]:
    """(obs (T, O), action (T, A)) float64 of a recording in the checkpoint's column layout (``state["data"]``)."""
    obs_fields = Columns.of(describe["columns"])
    for topic in describe["obs_topics"]:
        if Columns.of_recording(rec, [topic]) != obs_fields.of_topic(topic):
            raise DataError(f"{rec.path}: the fields of {topic} differ from the checkpoint's; use runs of the "
                            "plant the model was trained on")
    chans = [rec.channel(t) for t in (*describe["obs_topics"], *describe["action_topics"])]
    T = min(len(c) for c in chans)
    obs = np.concatenate([rec.channel(c.topic).data[c.field][:T].reshape(T, -1).astype(np.float64)
                          for c in obs_fields], 1)
    action = np.concatenate([rec.channel(t).matrix()[:T] for t in describe["action_topics"]], 1)
    if action.shape[1] != describe["spec"]["action_size"]:
        raise DataError(f"{rec.path}: action size {action.shape[1]}, the checkpoint's is "
                        f"{describe['spec']['action_size']}")
    return obs, action


def anchors_of(steps: int, cfg: RolloutConfig) -> np.ndarray:
    if cfg.context > steps - 1:
        raise DataError(f"the run has {steps} steps: --context must be at most {steps - 1}")
    return np.arange(cfg.context - 1, steps - 1, cfg.every)


@torch.no_grad()
def filter_run(model, obs: np.ndarray, action: np.ndarray, anchors) -> dict:
    """Filter a whole run (obs (T, O), action (T, A)) with the posterior mode, keeping the state after each anchor.

    The RSSM's state after step t is {"h": h_t, "z": z_t, "a": a_t normalised}, so one pass gives every anchor's; other
    dynamics (the transformer keeps its attention history in the state) filter in chunks that end at the anchors.
    Returns {"states": the dynamics state after each anchor, "pred" (T, O), "kl" (T,), "kl_terms" (T, S)}.
    """
    device = model.obs_mean.device
    o = torch.as_tensor(obs, dtype=torch.float32, device=device)[None]
    a = torch.as_tensor(action, dtype=torch.float32, device=device)[None]
    T, marks = o.shape[1], sorted({int(x) for x in anchors})
    one_pass = model.cfg.kind == "rssm"
    state, start, states, parts = None, 0, [], []
    for end in [T] if one_pass else sorted({m + 1 for m in marks} | {T}):
        first = torch.zeros(1, end - start, dtype=torch.bool, device=device)
        first[0, 0] = start == 0
        out = model.observe(o[:, start:end], a[:, start:end], first, state=state, mode=True)
        state = out["state"]
        if one_pass and model.design == "anchored":
            states = [model.state_after(out, m) for m in marks]
        elif one_pass:  # what RSSM.observe returns as its last state, at every anchor (a: the dynamics' input)
            h, z, a_in = out["post"]["h"], out["post"]["z"], model.norm_action(a)
            states = [{"h": h[:, m], "z": z[:, m], "a": a_in[:, m]} for m in marks]
        elif end - 1 in marks:
            states.append(state)
        parts.append((out["pred"][0], out["kl"][0], kl_per_variable(out["post"]["post"][0], out["prior"][0],
                                                                    model.cfg)))
        start = end
    pred, kl, terms = (torch.cat(p).float().cpu().numpy() for p in zip(*parts))
    return {"states": states, "pred": pred, "kl": kl, "kl_terms": terms}


def quantiles(x: np.ndarray, qs) -> np.ndarray:
    """np.quantile(x, qs, axis=0) (linear interpolation) by one sort along the samples: (len(qs), ...)."""
    s = np.sort(x, axis=0)
    pos = np.asarray(qs, np.float64) * (len(x) - 1)
    lo = np.floor(pos).astype(int)
    hi = np.minimum(lo + 1, len(x) - 1)
    f = (pos - lo).astype(x.dtype).reshape((-1,) + (1,) * (x.ndim - 1))
    return s[lo] * (1 - f) + s[hi] * f


def _seeded(seed: int, key: int) -> int:
    return int(np.random.SeedSequence([seed, key]).generate_state(1)[0])


@torch.no_grad()
def imagine_from(model, state: dict, actions: np.ndarray, samples: int, seed: int, key: int) -> np.ndarray:
    """K imagined trajectories (K, B, H, O) float32 from ``state`` (batch B) under actions (B, H, A), after
    ``torch.manual_seed(SeedSequence([seed, key]))``, without touching the global generator."""
    device = model.obs_mean.device
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(_seeded(seed, key))
        out = model.imagine(state, torch.as_tensor(actions, dtype=torch.float32, device=device), samples=samples)
    return out["obs"].float().cpu().numpy()


GROUP = 64
"""Anchors imagined together in one batched ``model.imagine`` call."""


def stack_states(states: list[dict]) -> dict:
    """Dynamics states (batch-first tensors) side by side along the batch."""
    return {k: torch.cat([s[k] for s in states]) for k in states[0]}


def forecast(model, filtered: dict, action: np.ndarray, anchors: np.ndarray, cfg: RolloutConfig,
             progress=None) -> Forecast:
    """Re-anchored forecasts under the recorded actions (held after the run's last step).

    Anchors go in groups of GROUP consecutive ones: group g stacks their states into one ``model.imagine`` call
    (K samples) after ``torch.manual_seed(SeedSequence([seed, g]))``. progress: callable(anchors done).
    """
    T, H, K, qs = len(action), cfg.horizon, cfg.samples, cfg.quantiles
    pred = filtered["pred"]
    traj = np.empty((K, len(anchors), H + 1, pred.shape[1]), np.float32)
    traj[:, :, 0] = pred[anchors]  # step a of the forecast from a: the posterior reconstruction
    for g, lo in enumerate(range(0, len(anchors), GROUP)):
        a = anchors[lo:lo + GROUP]
        idx = np.minimum(a[:, None] + np.arange(H), T - 1)  # a_t .. a_{t+H-1}, the last one held past the end
        state = stack_states(filtered["states"][lo:lo + GROUP])
        traj[:, lo:lo + len(a), 1:] = imagine_from(model, state, action[idx], K, cfg.seed, g)
        if progress is not None:
            progress(len(a))
    return Forecast(np.asarray(anchors, np.int64), quantiles(traj, qs).astype(np.float32),
                    traj.mean(0), traj.var(0), T)


def event_intervals(rec, t_ns: np.ndarray) -> list[dict]:
    """Ground-truth intervals (steps, inclusive) from /events: a fault lasts from its onset to the end of the run,
    a runaway from the first to the last sample of the true reactor temperature above the safety limit, any other
    event one step."""
    T, out = len(t_ns), []
    for e in rec.events:
        start = int(min(np.searchsorted(t_ns, round(e["t_s"] * 1e9)), T - 1))
        kind, name, end = e.get("kind", ""), e.get("name", ""), start
        if kind == "fault":
            end = T - 1
            target = f" on {e['target']}" if e.get("target") else ""
            label = f"fault: {name}{target} ({e.get('magnitude', 0):.3g} {e.get('unit', '')})".replace(" )", ")")
        elif kind == "runaway":
            limit = (rec.metadata.get("config") or {}).get("safety_limit_K")
            state = rec.channels.get("/cstr/state")
            if limit is not None and state is not None and "T_K" in state.data:
                above = np.flatnonzero(np.asarray(state.data["T_K"][:T]) > limit)
                end = int(above[-1]) if len(above) else T - 1
            else:
                end = T - 1
            label = f"runaway (T above {limit:g} K)" if limit is not None else "runaway"
        else:
            label = f"{kind}: {name}" if name else kind
        out.append({"label": label, "kind": kind, "start": start, "end": max(start, end)})
    return out


def body_poses(rec, columns, ghost_obs: np.ndarray | None) -> dict | None:
    """Real body poses of a dm_control run (recorded /physics xpos, xquat) and, where the model predicts qpos
    (it was trained with ``--obs /obs /physics``), the imagined poses: MuJoCo forward kinematics of the predicted
    qpos (ghost_obs (T, O), NaN rows: no forecast). None for plants without recorded geometry."""
    if "/geometry" not in rec.channels or "/physics" not in rec.channels:
        return None
    phys = rec.channel("/physics")
    geo = rec.channel("/geometry").spec
    T = len(ghost_obs) if ghost_obs is not None else len(phys)
    out = {"geoms": geo.extra_value("geoms", []), "names": geo.extra_value("bodies", [])[1:],
           "real_xpos": np.asarray(phys.data["xpos"][:T], np.float64),
           "real_xquat": np.asarray(phys.data["xquat"][:T], np.float64), "ghost_xpos": None, "ghost_xquat": None}
    qpos = Columns.of(columns).slices.get(("/physics", "qpos"))
    if qpos is None:
        return out
    offset = qpos.start
    if ghost_obs is None:
        return out
    from plants.mujoco import plants as mujoco_plants

    import mujoco

    sim = mujoco_plants.make_sim(rec.metadata["plant"], mujoco_plants.EpisodeConfig(steps=1))
    model, data = sim.model, mujoco.MjData(sim.model)
    xpos = np.full((T, model.nbody - 1, 3), np.nan)
    xquat = np.full((T, model.nbody - 1, 4), np.nan)
    for t in np.flatnonzero(np.isfinite(ghost_obs[:, offset])):
        data.qpos[:] = ghost_obs[t, offset:offset + model.nq]
        mujoco.mj_normalizeQuat(model, data.qpos)
        mujoco.mj_kinematics(model, data)
        xpos[t], xquat[t] = data.xpos[1:], data.xquat[1:]
    out["ghost_xpos"], out["ghost_xquat"] = xpos, xquat
    return out


# --- the rollout of recorded runs, with its KL threshold ------------------------------------------------------

KL_FALSE_ALARM_RATE = 0.01
"""Without a given or calibrated KL threshold, the share of the validation runs' steps above it: the threshold is
their 99th percentile of KL (interpolated, every step counted)."""
MAX_THRESHOLD_RUNS = 32
"""The KL threshold's percentile is taken over at most this many validation runs (the first by name)."""


def kl_threshold(model, runs, rate: float = KL_FALSE_ALARM_RATE) -> tuple[float, str]:
    """(threshold, nats; "Nth percentile of KL") of runs [(obs (T, O), action (T, A))]: the (1 - rate) quantile of
    their filtered KL over every step (``monitoring.threshold``, interpolated as np.percentile)."""
    kl = [filter_run(model, obs, act, [])["kl"] for obs, act in runs]
    return threshold(kl, rate, warmup=0, method="linear"), f"{100 * (1 - rate):g}th percentile of KL"


def validation_threshold(model, state: dict, checkpoint, data, files, kl: float | None = None, source: str = "",
                         names: bool = False) -> tuple[list[str] | None, float | None, str]:
    """(validation run names or None, KL threshold (nats) or None, where it came from) for a rollout of runs of the
    recordings ``files`` (found in ``data``) with the checkpoint ``state`` (read from ``checkpoint``).

    The threshold: ``kl`` (from ``source``) where given; else the KL threshold stored with the checkpoint's monitor
    calibration (the KL that its calibration runs pass at its false-alarm rate; the calibration's "threshold" is on
    the smoothed monitor score, another scale); else :func:`kl_threshold` of the first MAX_THRESHOLD_RUNS
    validation runs. The validation runs (as training split the data) are loaded where the threshold or their
    ``names`` are asked for and the data hold two recordings or more; with one, the threshold is None where it is
    neither given nor stored (``run_rollouts`` takes it from the drawn runs). Raises CheckpointError where the
    data's channels are not the checkpoint's.
    """
    from worldmodel.config import run_config_from_dict
    from worldmodel.errors import CheckpointError
    from worldmodel.data.loader import load

    monitor = state.get("monitor")
    if kl is None and isinstance(monitor, dict) and "kl_threshold" in monitor:
        kl, source = float(monitor["kl_threshold"]), "the checkpoint's monitor calibration"
    if not (names or kl is None) or len(files) < 2:
        return None, kl, source
    run_cfg = run_config_from_dict(state["config"])
    ds = load(data, run_cfg.data, run_cfg.train.seq)
    if ds.describe() != state["data"]:
        raise CheckpointError(f"{checkpoint}: the data's channels differ from the checkpoint's")
    if kl is None:
        runs = ds.val[:MAX_THRESHOLD_RUNS]
        kl, source = kl_threshold(model, [(e.obs, e.action) for e in runs])
        source = f"{source} on {len(runs)} validation runs"
    return [e.name for e in ds.val], kl, source


def run_rollouts(model, describe: dict, recs, cfg: RolloutConfig, kl: float | None = None, source: str = "",
                 progress=None) -> tuple[list[RunRollout], list[str]]:
    """The :class:`RunRollout` of every recording (``plants.recording.Recording``) in the checkpoint's column
    layout ``describe``, with the KL threshold ``kl`` (nats, from ``source``; None: :func:`kl_threshold` of these
    runs), and one-line notes for the user. progress: a tqdm-like bar, ``reset(total forecasts)`` and
    ``update(forecasts done)``."""
    arrays = [run_arrays(rec, describe) for rec in recs]
    if kl is None:
        kl, source = kl_threshold(model, arrays)
        source = f"{source} on the drawn runs (no validation split: one recording)"
    if progress is not None:
        progress.reset(total=sum(len(anchors_of(len(obs), cfg)) for obs, _ in arrays))
    results, notes = [], []
    columns = Columns.of(describe["columns"])
    for rec, (obs, act) in zip(recs, arrays):
        anchors = anchors_of(len(obs), cfg)
        filtered = filter_run(model, obs, act, anchors)
        fc = forecast(model, filtered, act, anchors, cfg, progress=None if progress is None else progress.update)
        t_ns = rec.channel(describe["obs_topics"][0]).t_ns[:len(obs)]
        units = Columns.of_recording(rec, describe["obs_topics"]).units
        bodies = body_poses(rec, columns, fc.latest()[0])
        if bodies is not None and bodies["ghost_xpos"] is None:
            notes.append(f"{Path(rec.path).stem}: the model does not predict /physics qpos (train with --obs /obs "
                         "/physics for imagined bodies); drawing the real bodies only")
        results.append(RunRollout(
            rec.path, str(rec.metadata.get("plant", "")), t_ns, columns, units, obs, filtered["pred"],
            filtered["kl"], filtered["kl_terms"], fc, event_intervals(rec, t_ns), bodies, kl, source,
            sample_period_s=rec.sample_period_s))
    return results, notes
