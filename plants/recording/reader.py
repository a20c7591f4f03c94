"""Read recordings into numpy arrays, one column per field (columnar), with a cache of decoded arrays.

``read(path)`` loads one file; ``read_many(paths)`` loads files and folders (searched recursively for ``*.mcap``)
and keeps the decoded arrays in a cache keyed by every file's path, size and modification time, so a second load
of the same data is a single file read. Problems raise :class:`RecordingError` with a one-line message that names
the file and says what to do; every chunk's CRC is checked (:mod:`.integrity`), and a damaged span raises, or is
left out and reported where the caller asks for that; a truncated file is read up to its last complete chunk and
flagged.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.records import Channel as McapChannel
from mcap.records import Message, Metadata, Schema

from plants.files import replacing

from . import codec, integrity
from .columns import sample_period_s
from .schema import ChannelSpec, message_class_from_schema
from .writer import FORMAT_VERSION, METADATA_NAME

MAGIC = integrity.MAGIC
CACHE_VERSION = 3
"""Bump when the decoded layout changes, so that old cache entries are not used (3: a truncated foreign file's
first run carries its warning; 2: channel specs carry their file's schema)."""


class RecordingError(Exception):
    """A recording cannot be used; the message is one line meant for the user."""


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


def decode_metadata(data: dict[str, str]) -> dict:
    """The ``worldmodel`` metadata record's values, JSON-decoded where they are JSON (else the string as stored)."""
    out = {}
    for k, v in data.items():
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out


def check_version(path: str | os.PathLike, metadata: dict) -> None:
    """Raise RecordingError unless the recording's format version (decoded ``metadata``) is one this reader reads."""
    version = str(metadata.get("format_version", ""))
    if version.split(".")[0] != FORMAT_VERSION.split(".")[0]:
        raise RecordingError(f"{path}: recording format version {version or '(none)'} is not supported "
                             f"(this reader reads {FORMAT_VERSION.split('.')[0]}.x); re-record it or upgrade")


def check_magic(path: str | os.PathLike, head: bytes | None = None) -> None:
    """Raise RecordingError unless the file starts with the MCAP magic bytes. head: its first bytes where they are
    read already (at least ``len(MAGIC)`` of them), else they are read from ``path``."""
    if head is None:
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
    if head[:len(MAGIC)] != MAGIC:
        raise RecordingError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")


def channel_spec(path, channel: McapChannel, schema: Schema | None) -> ChannelSpec | None:
    """The layout of a channel as its metadata and schema record give it (field numbers and types from the
    schema); None for a channel without a ``fields`` list (another tool's, such as the Foxglove log). Raises
    RecordingError, one line naming the file and the channel, where the channel is not one this reader decodes."""
    meta = dict(channel.metadata)
    if "fields" in meta and (schema is None or schema.encoding != "protobuf" or channel.message_encoding != "protobuf"):
        what = (f"message encoding {channel.message_encoding!r}" if channel.message_encoding != "protobuf" else
                "no schema" if schema is None else f"schema encoding {schema.encoding!r}")
        raise RecordingError(f"{path}: channel {channel.topic} has {what}; channels with a field list are protobuf "
                             f"with a FileDescriptorSet schema (docs/recording-format.md)")
    try:
        return ChannelSpec.from_metadata(channel.topic, schema.name if schema else "", meta,
                                         schema.data if schema else None)
    except ValueError as exc:
        raise RecordingError(f"{path}: {exc} (docs/recording-format.md)") from None


DAMAGED = ("error", "skip")
"""What :func:`read` does with a damaged span: raise, or leave it out, read the rest and report it."""


def read(path: str | os.PathLike, topics: list[str] | None = None, check_finite: bool = True,
         damaged: str = "error") -> Recording:
    """Read one recording. topics: the numeric channels to require and decode (default: all of them).

    Every chunk's CRC is checked, and the summary section's (and the data section's, where its writer stored
    one). damaged: what a damaged span (a chunk that fails its CRC or does not decompress or parse, a damaged
    record length, a summary that fails its CRC) does: ``"error"`` raises RecordingError naming the first one,
    ``"skip"`` leaves it out, reads everything else and lists it in ``Recording.damaged`` and ``warnings``.
    Raises RecordingError for a missing or non-MCAP file, an unknown format version, missing channels, or
    (with check_finite) NaN/inf values in a numeric channel. A truncated file (no footer) is read up to its last
    complete record and flagged ``truncated``.
    """
    if damaged not in DAMAGED:
        raise ValueError(f"damaged must be one of {', '.join(DAMAGED)}, not {damaged!r}")
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    size = path.stat().st_size
    with open(path, "rb") as f:
        check_magic(path, f.read(len(MAGIC)))
        try:
            walked = integrity.walk(f, size)
        except integrity.UnsupportedCompression as exc:
            raise RecordingError(f"{path}: its chunks use {exc} compression, which this installation cannot "
                                 f"decompress") from None
    truncated = walked.truncated

    schemas: dict[int, Schema] = {}
    channels: dict[int, McapChannel] = {}
    messages: dict[int, list[Message]] = {}
    metadata_raw: dict[str, str] | None = None
    for record in walked.summary_records + walked.records:  # the summary's copies first, for damaged chunks
        if isinstance(record, Message):
            messages.setdefault(record.channel_id, []).append(record)
        elif isinstance(record, McapChannel):
            channels[record.id] = record
        elif isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Metadata) and record.name == METADATA_NAME:
            metadata_raw = dict(record.metadata)
    topic_of = {c.id: c.topic for c in channels.values()}
    spans = [d.describe(topic_of) for d in walked.damage]
    if spans and (damaged == "error" or metadata_raw is None):
        more = f" (and {len(spans) - 1} more damaged span(s))" if len(spans) > 1 else ""
        raise RecordingError(f"{path}: damaged {spans[0]}{more}; re-record the run or leave the file out")
    if metadata_raw is None:
        if truncated:
            raise RecordingError(f"{path}: damaged MCAP file with nothing readable (it ends before its "
                                 f"'{METADATA_NAME}' metadata record)")
        raise RecordingError(f"{path}: MCAP file without a '{METADATA_NAME}' metadata record: not a worldmodel "
                             f"recording (see docs/recording-format.md)")
    metadata = decode_metadata(metadata_raw)
    check_version(path, metadata)

    rec = Recording(str(path), metadata, {}, truncated=truncated, damaged=spans)
    rec.warnings.extend(f"{path}: damaged {d}; left out" for d in spans)
    by_topic = {c.topic: c for c in channels.values()}
    for c in channels.values():
        rec.message_counts[c.topic] = len(messages.get(c.id, []))
        rec.schemas[c.topic] = schemas[c.schema_id].name if c.schema_id in schemas else ""
    wanted = list(by_topic) if topics is None else list(topics)
    missing = [t for t in wanted if t not in by_topic]
    if missing:
        raise RecordingError(f"{path}: missing channel(s) {', '.join(missing)}; it has "
                             f"{', '.join(sorted(by_topic)) or 'none'}")

    for topic in wanted:
        c = by_topic[topic]
        spec = channel_spec(path, c, schemas.get(c.schema_id))
        if spec is None:
            if topics is not None:
                raise RecordingError(f"{path}: channel {topic} carries no worldmodel field list")
            continue
        msgs = messages.get(c.id, [])
        t_ns = np.fromiter((m.log_time for m in msgs), dtype=np.int64, count=len(msgs))
        if len(t_ns) > 1 and np.any(np.diff(t_ns) < 0):
            order = np.argsort(t_ns, kind="stable")
            msgs, t_ns = [msgs[i] for i in order], t_ns[order]
        if spec.role == "event" or not spec.numeric:
            cls = message_class_from_schema(spec.message, schemas[c.schema_id].data)
            for m in msgs:
                msg = cls.FromString(m.data)
                rec.events.append({"topic": topic, "t_s": m.log_time / 1e9,
                                   **{f.name: getattr(msg, f.name) for f in spec.fields}})
            continue
        try:
            data = codec.decode(spec, [m.data for m in msgs])
        except Exception as exc:  # noqa: BLE001 - foreign or damaged payloads
            raise RecordingError(f"{path}: channel {topic} does not decode as {spec.message}: {exc}") from None
        rec.channels[topic] = Channel(spec, t_ns, data)
        if check_finite and spec.role in ("observation", "action", "state", "reward"):
            for name, values in data.items():
                if not len(values):  # a channel declared without messages
                    continue
                bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
                if bad.any():
                    first = t_ns[np.argmax(bad)] / 1e9
                    raise RecordingError(f"{path}: channel {topic} field {name} has non-finite (NaN/inf) values "
                                         f"in {int(bad.sum())} messages, first at t = {first:.1f} s")
    rec.events.sort(key=lambda e: e["t_s"])
    if truncated:
        n = min((len(c) for c in rec.channels.values()), default=0)
        rec.warnings.append(f"{path} is truncated (incomplete write); recovered {n} complete messages per channel")
    return rec


def find(paths: list[str | os.PathLike] | str | os.PathLike) -> list[Path]:
    """The recordings named by files and folders (folders searched recursively), sorted, without duplicates."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(q for q in p.rglob("*.mcap") if q.is_file())
            if not found:
                raise RecordingError(f"{p}: folder holds no .mcap recordings")
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise RecordingError(f"{p}: no such file or folder")
    seen, unique = set(), []
    for p in out:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(p)
    return unique


def cache_dir() -> Path:
    """Where decoded arrays are cached: $WORLDMODEL_CACHE, else $XDG_CACHE_HOME/worldmodel, else ~/.cache."""
    if os.environ.get("WORLDMODEL_CACHE"):
        return Path(os.environ["WORLDMODEL_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "worldmodel" / "recordings"


def _cache_key(files: list[Path], topics, check_finite: bool, source: dict | None = None) -> str:
    h = hashlib.sha256()
    h.update(json.dumps([CACHE_VERSION, FORMAT_VERSION, topics, check_finite] + ([source] if source else [])).encode())
    for p in files:
        st = p.stat()
        h.update(f"{p.resolve()}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:32]


def _save_cache(entry: Path, runs: list[Recording]) -> None:
    """Store decoded runs as one .npy file per (topic, field) column, concatenated over runs, plus an index."""
    groups: dict[tuple, list[np.ndarray]] = {}
    skeletons = []
    for rec in runs:
        layout = {}
        for topic, ch in rec.channels.items():
            cols = {"__t_ns__": ch.t_ns, **ch.data}
            refs = {}
            for name, arr in cols.items():
                gkey = (topic, name, arr.dtype.str, arr.shape[1:])
                parts = groups.setdefault(gkey, [])
                start = sum(len(a) for a in parts)
                parts.append(arr)
                refs[name] = (gkey, start, start + len(arr))
            layout[topic] = (ch.spec, refs)
        skeletons.append((Recording(rec.path, rec.metadata, {}, rec.events, rec.message_counts, rec.schemas,
                                    rec.truncated, rec.warnings), layout))
    names = {gkey: f"c{i}.npy" for i, gkey in enumerate(groups)}
    index = pickle.dumps((names, skeletons), protocol=pickle.HIGHEST_PROTOCOL)  # fails before anything is written
    with replacing(entry) as tmp:
        tmp.mkdir(parents=True)
        for gkey, parts in groups.items():
            np.save(tmp / names[gkey], np.concatenate(parts) if parts else np.zeros(0))
        (tmp / "index.pkl").write_bytes(index)


def _load_cache(entry: Path) -> list[Recording]:
    """Inverse of _save_cache; columns are read-only memory maps, so loading costs almost nothing."""
    with open(entry / "index.pkl", "rb") as f:
        names, skeletons = pickle.load(f)
    columns = {gkey: np.load(entry / name, mmap_mode="r") for gkey, name in names.items()}
    runs = []
    for rec, layout in skeletons:
        for topic, (spec, refs) in layout.items():
            cols = {name: columns[gkey][a:b] for name, (gkey, a, b) in refs.items()}
            rec.channels[topic] = Channel(spec, cols.pop("__t_ns__"), cols)
        runs.append(rec)
    return runs


def read_many(paths, topics: list[str] | None = None, check_finite: bool = True, cache: bool = True,
              progress=None, source=None) -> list[Recording]:
    """Read every recording under ``paths`` (files or folders). With ``cache``, decoded columns are stored under
    :func:`cache_dir` and memory-mapped on the next call while no file changed. progress: callable(n_done).

    source: a :class:`.resample.Source` (or its dict): the files are read by field path and aligned to one clock
    (:func:`.resample.read_source`), one recording per segment; without a rate, the first file's clock is every
    file's.
    """
    files = find(paths)
    if source is not None:
        from .resample import Source

        source = Source.of(source)
    key_source = source.to_dict() if source is not None else None
    entry = cache_dir() / _cache_key(files, topics, check_finite, key_source) if cache else None
    if entry is not None and (entry / "index.pkl").is_file():
        try:
            return _load_cache(entry)
        except Exception:  # noqa: BLE001 - a damaged cache entry is rebuilt
            shutil.rmtree(entry, ignore_errors=True)
    runs = []
    for p in files:
        if source is not None:
            from .resample import read_source

            runs.extend(read_source(p, source))
            if source.rate_hz is None:
                source = Source.of({**source.to_dict(), "rate_hz": 1 / runs[-1].metadata["sample_period_s"]})
        else:
            runs.append(read(p, topics, check_finite))
        if progress is not None:
            progress(1)
    if entry is not None:
        try:
            entry.parent.mkdir(parents=True, exist_ok=True)
            _save_cache(entry, runs)
        except Exception:  # noqa: BLE001 - a cache that cannot be written (read-only, full) costs speed only
            pass  # _save_cache leaves no temporary folder behind (plants.files.replacing)
    return runs
