"""The commands' output files: their paths checked before any work, and a full file system reported in one line.

A write that fails for want of space (a full file system, a quota, a file-size limit) raises
:class:`NoSpaceError`, whose message is ``no space left on device: PATH`` with PATH the file the user asked
for (not its temporary name); what was complete stays as it was: the atomic writes of :mod:`plants.files`
leave the earlier file, and :func:`append` leaves a log with whole lines only. :func:`folder` and :func:`file`
check an output path before a command does any work. Nothing here imports torch.
"""

from __future__ import annotations

import errno
import os
from contextlib import contextmanager
from pathlib import Path

FULL = {errno.ENOSPC: "no space left on device", errno.EDQUOT: "disk quota exceeded",
        errno.EFBIG: "file too large"}
"""The errors of a write that did not fit, and their messages."""


class NoSpaceError(OSError):
    """A write did not fit on its file system: ``no space left on device: PATH`` (or ``disk quota exceeded``,
    ``file too large``)."""

    def __init__(self, path: str | os.PathLike, code: int = errno.ENOSPC):
        super().__init__(code, FULL[code], os.fspath(path))

    def __str__(self) -> str:
        return f"{self.strerror}: {self.filename}"


@contextmanager
def writing(path: str | os.PathLike):
    """A block that writes ``path``: a write in it that does not fit raises NoSpaceError naming ``path``."""
    try:
        yield
    except NoSpaceError:
        raise
    except OSError as exc:
        if exc.errno in FULL:
            raise NoSpaceError(path, exc.errno) from None
        raise


def append(path: str | os.PathLike, text: str) -> None:
    """Append ``text`` to ``path`` (made if missing), whole or not at all: a write that fails (no space, Ctrl-C)
    cuts the file back to its size before, so a log keeps whole lines only."""
    data = memoryview(text.encode())
    with writing(path):
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
        try:
            start = os.fstat(fd).st_size
            try:
                while data:
                    data = data[os.write(fd, data):]
            except BaseException:
                os.ftruncate(fd, start)
                raise
        finally:
            os.close(fd)


def _made_below(path: Path) -> tuple[Path, list[Path]]:
    """(the nearest existing ancestor of ``path``, the folders that would be made below it)."""
    missing = []
    while not path.exists() and path != path.parent:
        missing.append(path)
        path = path.parent
    return path, missing


def _creatable(path: Path, flag: str, named: Path) -> None:
    """The folder ``path`` exists or can be made (its nearest existing ancestor is a writable folder)."""
    base, _ = _made_below(path)
    if not base.is_dir():
        raise NotADirectoryError(f"{flag} {named}: {base} is a file, not a folder")
    if not os.access(base, os.W_OK | os.X_OK):
        raise PermissionError(f"{flag} {named}: {base} is not writable")


def folder(path: str | os.PathLike, flag: str = "--out") -> Path:
    """Check, before any work, that the output folder ``path`` is one or can be made; returns it as a Path."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(f"{flag} {path} exists and is not a folder")
    _creatable(path, flag, path)
    return path


def file(path: str | os.PathLike, flag: str = "--out") -> Path:
    """Check, before any work, that the output file ``path`` is not a folder and its folder can be made; returns
    it as a Path."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{flag} {path} is a folder; it names a file")
    _creatable(path.parent, flag, path)
    return path
