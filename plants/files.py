"""Files written whole or not at all, and JSON output: the one home of both for ``plants`` and ``worldmodel``.

Every write goes to a temporary name beside the final one (``NAME.tmp-PID``, which readers of recordings ignore
and .gitignore lists), then one rename replaces the final name: a file with the final name is always complete,
and an interrupted write leaves the earlier file, or none.
"""

from __future__ import annotations

import dataclasses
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
def replacing(path: str | os.PathLike, keep_suffix: bool = False) -> Iterator[Path]:
    """Yields a temporary path beside ``path`` to write (a file or a folder), incrementally if need be. When the
    block ends without an exception, what was written there replaces ``path`` in one rename; the temporary is
    removed in every case (a Ctrl-C in the block leaves ``path`` as it was)."""
    path = Path(path)
    tmp = temporary_name(path, keep_suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.is_dir() and not tmp.is_symlink():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)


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
