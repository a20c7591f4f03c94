"""Files written whole or not at all, and JSON output: the one home of both for ``plants`` and ``worldmodel``.

Every write goes to a temporary name beside the final one (``NAME.tmp-PID``, which readers of recordings ignore
and .gitignore lists), then one rename replaces the final name: a file with the final name is always complete,
and an interrupted write leaves the earlier file, or none. A write that must not replace anything
(``clobber=False``) publishes with a hard link instead, which fails when the final name appeared meanwhile. A writer
killed outright leaves its temporary behind; :func:`remove_dead_temporaries` removes those whose PID is gone.
"""

from __future__ import annotations

import dataclasses
import errno
import glob
import json
import os
import re
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

import numpy as np


def temporary_name(path: str | os.PathLike, keep_suffix: bool = False) -> Path:
    """``NAME.tmp-PID`` beside ``path`` (``NAME.tmp-PID.SUFFIX`` with ``keep_suffix``, for writers that tell the
    format by the suffix)."""
    path = Path(path)
    return path.with_name(f"{path.name}.tmp-{os.getpid()}{path.suffix if keep_suffix else ''}")


@contextmanager
def replacing(path: str | os.PathLike, keep_suffix: bool = False, clobber: bool = True) -> Iterator[Path]:
    """Yields a temporary path beside ``path`` to write (a file or a folder), incrementally if need be. When the
    block ends without an exception, what was written there replaces ``path`` in one rename; the temporary is
    removed in every case (a Ctrl-C in the block leaves ``path`` as it was).

    clobber False (files only): never replace a ``path`` that exists when the block ends, even one that appeared
    while it ran (another writer): FileExistsError, and ``path`` is left as it is."""
    path = Path(path)
    tmp = temporary_name(path, keep_suffix)
    try:
        yield tmp
        if clobber:
            os.replace(tmp, path)
        else:
            publish(tmp, path)
    finally:
        if tmp.is_dir() and not tmp.is_symlink():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)


def publish(tmp: str | os.PathLike, path: str | os.PathLike) -> None:
    """Give the finished file ``tmp`` the name ``path`` unless that name exists (checked and taken in one step: a
    hard link, then ``tmp`` is removed); FileExistsError if it does. On a file system without hard links, a check
    and a rename (another writer could slip in between)."""
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise FileExistsError(f"{path} appeared while this command was writing it (another writer?); "
                              f"it was left as it is") from None
    except OSError as exc:
        if exc.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.ENOSYS, errno.EXDEV, errno.EMLINK):
            raise
        if os.path.lexists(path):
            raise FileExistsError(f"{path} appeared while this command was writing it (another writer?); "
                                  f"it was left as it is") from None
        os.rename(tmp, path)
        return
    os.unlink(tmp)


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this machine (a zombie, finished but not yet reaped, counts as gone)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0] != b"Z"
    except (OSError, IndexError):
        return True


_TEMPORARY = re.compile(r"\.tmp-(\d+)(\.[^.]*)?")


def remove_dead_temporaries(path: str | os.PathLike) -> list[Path]:
    """Remove the temporaries of ``path`` (``NAME.tmp-PID``, with or without the suffix) left by writers that are no
    longer running; a live writer's temporary is kept. Returns those removed."""
    path = Path(path)
    removed = []
    for tmp in path.parent.glob(f"{glob.escape(path.name)}.tmp-*"):
        m = _TEMPORARY.fullmatch(tmp.name[len(path.name):])
        if m is None or pid_alive(int(m.group(1))):
            continue
        if tmp.is_dir() and not tmp.is_symlink():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        removed.append(tmp)
    return removed


def write_atomic(path: str | os.PathLike, write: Callable[[Path], object]) -> None:
    """``write(tmp)`` writes the file at ``tmp`` (same folder, same suffix); then tmp replaces ``path``."""
    with replacing(path, keep_suffix=True) as tmp:
        write(tmp)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    write_atomic(path, lambda p: p.write_text(text))


def jsonable(value):
    """``json.dumps``'s ``default``: numpy scalars as numbers, arrays as (nested) lists, dataclasses as dicts,
    anything else as its ``str``."""
    if isinstance(value, (np.integer, np.floating, np.bool_)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    return str(value)


_NUMBER_LIST = re.compile(r"\[\s+([-+0-9.eEnul,\s]*?)\s+\]")


def write_json(path: str | os.PathLike, obj, *, allow_nan: bool = True, compact_lists: bool = False,
               newline: bool = False) -> None:
    """``obj`` as JSON (indent 1, keys in their order, values converted by :func:`jsonable`), written atomically
    into ``path``'s folder (made if missing).

    allow_nan False: a non-finite number is an error (strict JSON) instead of ``NaN``/``Infinity``.
    compact_lists: every list of numbers (and nulls) on one line, so a matrix is one row per line.
    newline: end the file with a newline.
    """
    text = json.dumps(obj, indent=1, default=jsonable, allow_nan=allow_nan)
    if compact_lists:
        text = _NUMBER_LIST.sub(lambda m: "[" + re.sub(r"\s+", " ", m.group(1)) + "]", text)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, text + "\n" if newline else text)
