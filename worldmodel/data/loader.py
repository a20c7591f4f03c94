"""Training data from recordings: channel selection, a split by run, normalisation, random subsequences.

Every run becomes arrays obs (T, O), action (T, A) and, where the plant records them, reward (T,) and continue
(T,) flags (the recorded discount), with its sample clock: the stamps t_ns (T,) and the sample period. Observation
columns (:class:`plants.recording.Columns`) are the fields of the chosen channels, flattened, in channel then field
order; each channel is one decoder group. Runs are split into training and validation by run,
never by time; normalisation statistics come from the training split only.

Files without this project's metadata record (ROS 2 bags, other writers' MCAP), or any file when the
configuration names field paths (``/joint_states.position``) or a rate, are read by field path and aligned to one
sample clock (:mod:`plants.recording.foreign.resample`), one run per segment: :func:`read_runs` is the one place that
decides, for training and for every command that reads data with a checkpoint's ``DataConfig``.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np

from plants.recording import Columns, Recording, RecordingError, find, read, read_many
from plants.recording.columns import group_name
from plants.recording.foreign.resample import Source, is_field_path, split_segment, topics
from plants.recording.own.peek import has_metadata_record

from worldmodel.config import DataConfig
from worldmodel.model.world_model import DataSpec
from worldmodel.errors import DataError  # noqa: F401 - raised here, importable from here




@dataclass
class Episode:
    name: str
    obs: np.ndarray
    """(T, O) float32, physical units."""
    action: np.ndarray
    """(T, A) float32."""
    reward: np.ndarray | None = None
    cont: np.ndarray | None = None
    t_ns: np.ndarray | None = None
    """(T,) int64: when each step was sampled, ns since the run's start."""
    sample_period_s: float | None = None
    """The run's sample period, seconds (``Recording.sample_period_s``)."""

    def __len__(self) -> int:
        return len(self.obs)


@dataclass
class Dataset:
    spec: DataSpec
    obs_topics: tuple[str, ...]
    action_topics: tuple[str, ...]
    columns: Columns
    """Every observation field, in column order."""
    train: list[Episode]
    val: list[Episode]
    obs_mean: np.ndarray
    obs_std: np.ndarray
    act_mean: np.ndarray
    act_std: np.ndarray
    warnings: list[str]
    config: DataConfig | None = None
    """The data configuration as read: for foreign files, with the clock its reading used (``rate_hz``), which
    is what a checkpoint stores."""

    @functools.cached_property
    def readings(self) -> list:
        """The physical readings (:mod:`worldmodel.data.readings`), vector fields' bases fitted on the
        training runs."""
        from worldmodel.data.readings import fit

        return fit(self.columns, [ep.obs for ep in self.train], self.obs_mean, self.obs_std)

    def describe(self) -> dict:
        """What a checkpoint must match: channels, fields and sizes."""
        return {"obs_topics": list(self.obs_topics), "action_topics": list(self.action_topics),
                "columns": self.columns.stored(), "spec": self.spec.to_dict()}


def _default_topics(rec: Recording, key: str, role: str) -> list[str]:
    topics = rec.metadata.get(key)
    return list(topics) if topics else rec.topics(role)


def _episode(rec: Recording, obs_topics, action_topics, reward_topics) -> Episode:
    chans = [rec.channel(t) for t in (*obs_topics, *action_topics, *reward_topics)]  # one clear error if absent
    n = min(len(c) for c in chans)
    t0 = chans[0].t_ns[:n]
    for c in chans[1:]:
        if not np.array_equal(c.t_ns[:n], t0):
            raise DataError(f"{rec.path}: channels {chans[0].topic} and {c.topic} are not sampled at the same times")
    obs = np.concatenate([rec.channel(t).matrix()[:n] for t in obs_topics], 1).astype(np.float32)
    action = np.concatenate([rec.channel(t).matrix()[:n] for t in action_topics], 1).astype(np.float32)
    reward = cont = None
    if reward_topics:
        ch = rec.channel(reward_topics[0])
        reward = ch.data["reward"][:n].reshape(n).astype(np.float32)
        if "discount" in ch.data:
            cont = (ch.data["discount"][:n].reshape(n) > 0).astype(np.float32)
    return Episode(rec.path, obs, action, reward, cont, t0, rec.sample_period_s)


def source_of(paths, cfg: DataConfig) -> Source | None:
    """How the recordings ``paths`` are read under ``cfg``: None as this project's recordings (plain topics, no
    rate, and the first file carries the metadata record), else the :class:`Source` of their field paths. Raises
    DataError, one line, for a foreign file without --obs and --action."""
    names = (*cfg.obs, *cfg.action)
    files = find(paths)
    if cfg.rate_hz is None and not any(is_field_path(n) for n in names) and has_metadata_record(files[0]):
        return None
    info = f"run 'worldmodel info {files[0]}' to see its field paths"
    if not cfg.obs or not cfg.action:
        what = "has no worldmodel metadata record (a ROS 2 bag or another writer's MCAP)" \
            if cfg.rate_hz is None and not any(is_field_path(n) for n in names) else "is read by field path"
        raise DataError(f"{files[0]}: {what}; choose its observations and actions with --obs and --action "
                        f"/topic.field ... ({info})")
    try:
        return Source(tuple(cfg.obs), tuple(cfg.action), cfg.rate_hz, cfg.gap_periods)
    except ValueError as exc:
        raise DataError(f"{exc} ({info})") from None


def read_runs(paths, cfg: DataConfig, cache: bool = True, progress=None) -> list[Recording]:
    """The runs of the recordings ``paths`` (files or folders) as ``cfg`` reads them (:func:`source_of`); a
    foreign file gives one run per segment."""
    return read_many(paths, cache=cache, progress=progress, source=source_of(paths, cfg))


def read_run(name, cfg: DataConfig) -> list[Recording]:
    """The runs of one recording as ``cfg`` reads them: the file's (a foreign file's segments), or the one
    segment a ``FILE#segment-K`` name picks. RecordingError / DataError, one line, where it is not there."""
    file, k = split_segment(name)
    source = source_of([file], cfg)
    if source is None:
        return [read(file)]
    runs = read_many([file], source=source)
    if k is None:
        return runs
    picked = [r for r in runs if r.path == str(name)]
    if not picked:
        raise DataError(f"{name}: {file} has {len(runs)} segment(s) under this clock, not a segment {k}")
    return picked


def load(paths, cfg: DataConfig, seq: int, cache: bool = True, progress=None) -> Dataset:
    """Read recordings (files or folders) and prepare them for training with sequences of ``seq`` steps."""
    try:
        runs = read_runs(paths, cfg, cache=cache, progress=progress)
        if "source" in runs[0].metadata and cfg.rate_hz is None:  # the clock the files were read at
            cfg = dataclasses.replace(cfg, rate_hz=float(runs[0].metadata["source"]["rate_hz"]))
        return _load(runs, cfg, seq)
    except RecordingError as exc:
        raise DataError(str(exc)) from None


def _load(runs: list[Recording], cfg: DataConfig, seq: int) -> Dataset:
    first = runs[0]
    foreign = "source" in first.metadata
    obs_topics = tuple(topics(cfg.obs) if foreign else cfg.obs) or \
        tuple(_default_topics(first, "observation_channels", "observation"))
    action_topics = tuple(topics(cfg.action) if foreign else cfg.action) or \
        tuple(_default_topics(first, "action_channels", "action"))
    reward_topics = tuple(_default_topics(first, "reward_channels", "reward"))[:1]
    if not obs_topics:
        raise DataError(f"{first.path}: no observation channels; name them with --obs")
    if not action_topics:
        raise DataError(f"{first.path}: no action channels; name them with --action")
    columns = Columns.of_recording(first, obs_topics)
    groups = tuple((group_name(t), columns.of_topic(t).width) for t in obs_topics)
    episodes = []
    for rec in runs:
        ep = _episode(rec, obs_topics, action_topics, reward_topics)
        if Columns.of_recording(rec, obs_topics) != columns:
            raise DataError(f"{rec.path}: its observation fields differ from {first.path}'s; train on one plant")
        if episodes and ep.action.shape[1] != episodes[0].action.shape[1]:
            raise DataError(f"{rec.path}: its action size differs from the other runs'")
        episodes.append(ep)
    warnings = [w for rec in runs for w in rec.warnings]
    long_enough = [ep for ep in episodes if len(ep) >= seq]
    if not long_enough:
        longest = max(len(ep) for ep in episodes)
        raise DataError(f"no run is at least {seq} steps long (the longest has {longest}); lower --seq")
    if len(long_enough) < len(episodes):
        warnings.append(f"{len(episodes) - len(long_enough)} runs shorter than {seq} steps are left out")
    if len(long_enough) < 2:
        raise DataError("need at least 2 runs: validation holds out whole runs")
    order = np.random.default_rng(cfg.split_seed).permutation(len(long_enough))
    n_val = max(1, int(round(cfg.validation_fraction * len(long_enough))))
    if n_val >= len(long_enough):
        raise DataError(f"--validation-fraction {cfg.validation_fraction:g} holds out all {len(long_enough)} runs; "
                        f"lower it so that at least one run is left to train on")
    val = [long_enough[i] for i in sorted(order[:n_val])]
    train = [long_enough[i] for i in sorted(order[n_val:])]
    obs_all = np.concatenate([ep.obs for ep in train])
    act_all = np.concatenate([ep.action for ep in train])
    spec = DataSpec(groups, act_all.shape[1], has_reward=reward_topics != (),
                    has_continue=bool(reward_topics) and train[0].cont is not None)
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is refused below, in one line
        stats = obs_all.mean(0), _std(obs_all), act_all.mean(0), _std(act_all)
    _check_finite(stats, columns.labels(), Columns.of_recording(first, action_topics).labels(), train)
    return Dataset(spec, obs_topics, action_topics, columns, train, val, *stats, warnings, config=cfg)


def _std(x: np.ndarray) -> np.ndarray:
    s = x.std(0)
    return np.where(s > 1e-6 * (np.abs(x).mean(0) + 1e-12), s, 1.0).astype(np.float32)


def _check_finite(stats, obs_labels: list[str], action_labels: list[str], train: list[Episode]) -> None:
    """Raise DataError, naming the column and the run with its largest value, where a normalisation statistic
    (obs_mean, obs_std, act_mean, act_std) is not finite: values too large for float32 arithmetic."""
    for name, values, labels, key in zip(("obs_mean", "obs_std", "act_mean", "act_std"), stats,
                                         (obs_labels, obs_labels, action_labels, action_labels),
                                         ("obs", "obs", "action", "action")):
        bad = np.flatnonzero(~np.isfinite(values))
        if len(bad):
            col = int(bad[0])
            run = max(train, key=lambda ep: float(np.abs(getattr(ep, key)[:, col].astype(np.float64)).max()))
            peak = float(np.abs(getattr(run, key)[:, col].astype(np.float64)).max())
            more = f" (and {len(bad) - 1} more columns)" if len(bad) > 1 else ""
            raise DataError(f"{name} of {labels[col]} is not finite{more}: its values reach {peak:.3g} (in "
                            f"{run.name}), too large to train on; check or leave out that run")


class SequenceSampler:
    """Random subsequences of ``seq`` steps from the training runs, every valid start equally likely.

    Each rank of a distributed run draws from its own generator (seed, rank). The generator's state is part of
    the checkpoint, so a resumed run draws exactly the batches an uninterrupted one would.
    """

    def __init__(self, episodes: list[Episode], seq: int, batch: int, seed: int, rank: int = 0):
        self.episodes, self.seq, self.batch = episodes, seq, batch
        starts = np.array([len(ep) - seq + 1 for ep in episodes], dtype=np.float64)
        self.p = starts / starts.sum()
        self.rng = np.random.default_rng([seed, rank])

    def sample(self) -> dict[str, np.ndarray]:
        """{"obs": (B, T, O), "action": (B, T, A), "is_first": (B, T), optional "reward", "cont"}."""
        which = self.rng.choice(len(self.episodes), size=self.batch, p=self.p)
        starts = [self.rng.integers(0, len(self.episodes[i]) - self.seq + 1) for i in which]
        sl = [(self.episodes[i], s) for i, s in zip(which, starts)]
        out = {"obs": np.stack([ep.obs[s:s + self.seq] for ep, s in sl]),
               "action": np.stack([ep.action[s:s + self.seq] for ep, s in sl])}
        first = np.zeros((self.batch, self.seq), dtype=bool)
        first[:, 0] = True  # every subsequence starts from the initial state
        out["is_first"] = first
        if sl[0][0].reward is not None:
            out["reward"] = np.stack([ep.reward[s:s + self.seq] for ep, s in sl])
        if sl[0][0].cont is not None:
            out["cont"] = np.stack([ep.cont[s:s + self.seq] for ep, s in sl])
        return out

    def state_dict(self) -> dict:
        return {"rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]
