"""The output folder of a campaign: held for the campaign, checked before it starts, completed after an interruption.

:func:`campaign_output` holds the folder (:mod:`plants.lock`; the shards of one campaign share it), removes the
temporaries of writers that were killed (``run-NNNNN.mcap.tmp-PID`` whose PID is gone) and says which runs to
simulate: all of them into a folder without any; with ``overwrite``, all of them again; with ``resume``, the ones
whose file is missing or unfinished, after checking that every file there belongs to this campaign (its metadata
record, read without the messages, equals what this campaign would write, provenance aside). Anything else is a
FileExistsError, one line that says what to pass.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

from . import lock
from .files import remove_dead_temporaries
from .pool import run_path

PROVENANCE = ("format_version", "versions", "writer")
"""Metadata keys left out of the comparison: which software wrote a run, not what the run is."""
FIRST = ("plant", "seed", "campaign_runs", "steps", "run_index")
"""Compared first, so that a refusal names the difference a user recognises."""
_RUN = re.compile(r"run-(\d+)\.mcap")


def normalised(metadata: dict) -> dict:
    """``metadata`` as a recording stores and reads it back (JSON values), provenance left out."""
    return {k: json.loads(json.dumps(v, sort_keys=True)) for k, v in metadata.items() if k not in PROVENANCE}


def difference(found, wanted, prefix: str = "") -> tuple[str, object, object] | None:
    """The first (key path, found, wanted) where a metadata record differs from the one this campaign writes;
    None when they agree. Every key of ``wanted`` is compared; keys only ``found`` has are not (what a writer
    cannot know before the run, or a later writer's additions)."""
    if isinstance(found, dict) and isinstance(wanted, dict):
        keys = [k for k in FIRST if k in wanted] if not prefix else []
        for k in keys + [k for k in wanted if k not in keys]:
            if k not in found:
                return prefix + k, "(none)", wanted[k]
            diff = difference(found[k], wanted[k], f"{prefix}{k}.")
            if diff:
                return diff
        return None
    return None if found == wanted else (prefix.rstrip("."), found, wanted)


def _short(value) -> str:
    text = json.dumps(value) if not isinstance(value, str) else value
    return text if len(text) <= 40 else text[:37] + "..."


def _complete(path: Path, expected: dict) -> bool:
    """Whether the run file at ``path`` belongs to the campaign (``expected``: its metadata as this campaign writes
    it) and is finished; FileExistsError when it belongs to another campaign or cannot be read."""
    from .recording import RecordingError
    from .recording.own.peek import peek

    try:
        seen = peek(path)
    except (RecordingError, OSError) as exc:
        raise FileExistsError(f"{path} is not a readable recording of this campaign ({exc}); remove it, choose "
                              f"another --out, or pass --overwrite") from None
    diff = difference(normalised(seen.metadata), normalised(expected))
    if diff:
        key, there, here = diff
        raise FileExistsError(f"{path} belongs to another campaign ({key} {_short(there)} there, {_short(here)} "
                              f"in this one); choose another --out, or pass --overwrite to replace its runs")
    steps = seen.metadata.get("steps")
    return seen.finished and (seen.most_messages is None or not isinstance(steps, int) or seen.most_messages >= steps)


def to_simulate(out: Path, indices: list[int], runs: int, overwrite: bool, resume: bool,
                expected: Callable[[int], dict] | None) -> list[int]:
    """The run indices to simulate into ``out`` (see the module); removes this campaign's unfinished run files
    when resuming."""
    present = [i for i in indices if run_path(out, i).exists()]
    if not present or overwrite:
        return list(indices)
    if not resume:
        raise FileExistsError(f"{run_path(out, present[0])} already exists ({len(present)} of the {len(indices)} "
                              f"files); pass --resume to complete the campaign, --overwrite to replace it, or "
                              f"choose another --out")
    unfinished = [i for i in present if not _complete(run_path(out, i), expected(i))]
    others = sorted((int(m.group(1)), p) for p in out.glob("run-*.mcap") if (m := _RUN.fullmatch(p.name)))
    beyond = [p for i, p in others if i >= runs]
    if beyond:
        raise FileExistsError(f"{beyond[0]} is beyond this campaign of {runs} runs: the folder holds another "
                              f"campaign; choose another --out, or pass --overwrite")
    mine = set(indices)
    for i in [i for i, _ in others if i not in mine][:1]:  # another shard's run: of the same campaign?
        _complete(run_path(out, i), expected(i))
    for i in unfinished:  # this campaign's own run, cut short: simulated again, whole
        run_path(out, i).unlink()
    done = set(present) - set(unfinished)
    return [i for i in indices if i not in done]


def campaign_key(campaign: dict) -> str:
    return hashlib.sha256(json.dumps(campaign, sort_keys=True, default=str).encode()).hexdigest()[:16]


@contextmanager
def campaign_output(out_dir: str | os.PathLike, indices: list[int], runs: int, *, campaign: dict,
                    expected: Callable[[int], dict], overwrite: bool = False, resume: bool = False,
                    shard: tuple[int, int] = (0, 1), progress=None) -> Iterator[tuple[Path, list[int]]]:
    """Hold ``out_dir`` (made if missing) while the block simulates into it; yields (folder, indices to simulate).
    progress: callable(n runs done), told at once of the runs kept (``resume``), so that a bar over ``indices``
    ends full.

    campaign: what defines the campaign (seed, runs, settings), the key its shards share the folder by.
    expected(i): the metadata run i's file gets. Raises FileExistsError (files there that this must not replace,
    or files of another campaign) and plants.lock.FolderInUse (another writer holds the folder).
    """
    if overwrite and resume:
        raise ValueError("--resume completes a campaign and --overwrite replaces it: choose one")
    key = campaign_key(campaign) if shard[1] > 1 else None
    with lock.hold(out_dir, shared_key=key) as out:
        for i in indices:
            remove_dead_temporaries(run_path(out, i))
        todo = to_simulate(out, indices, runs, overwrite, resume, expected)
        if progress and len(todo) < len(indices):
            progress(len(indices) - len(todo))
        yield out, todo


def missing_runs(runs: list[dict]) -> dict | None:
    """From the metadata of a folder's runs (``run_index``, ``campaign_runs``, ``seed``): {"runs": n, "missing":
    [indices]} when they are one campaign with runs missing, else None."""
    sizes = {(r.get("campaign_runs"), r.get("seed")) for r in runs}
    if len(sizes) != 1:
        return None
    (size, _), = sizes
    if not isinstance(size, int):
        return None
    have = {r.get("run_index") for r in runs}
    missing = [i for i in range(size) if i not in have]
    return {"runs": size, "missing": missing} if missing else None
