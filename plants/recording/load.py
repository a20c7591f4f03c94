"""Recordings of either wing read by files and folders (:func:`find`), with a cache of their decoded arrays.

``read_many(paths)`` loads files and folders (searched recursively for ``*.mcap``): this format's recordings
(:func:`.own.reader.read`), or with a ``source`` other writers' files by field path, aligned to one clock
(:func:`.foreign.resample.read_source`). It keeps the decoded arrays in a cache keyed by every file's path, size
and modification time, so a second load of the same data is a single file read.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
from pathlib import Path

import numpy as np

from plants.files import replacing

from .base import RecordingError
from .foreign.resample import Source, read_source
from .own.reader import read
from .own.writer import FORMAT_VERSION
from .run import Channel, Recording

CACHE_VERSION = 3
"""Bump when the decoded layout changes, so that old cache entries are not used (3: a truncated foreign file's
first run carries its warning; 2: channel specs carry their file's schema)."""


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

    source: a :class:`.foreign.resample.Source` (or its dict): the files are read by field path and aligned to one
    clock (:func:`.foreign.resample.read_source`), one recording per segment; without a rate, the first file's
    clock is every file's.
    """
    files = find(paths)
    if source is not None:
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
