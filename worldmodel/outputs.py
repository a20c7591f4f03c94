"""The commands' output files: a full file system reported in one line, and nothing complete lost.

A write that fails for want of space (a full file system, a quota, a file-size limit) raises
:class:`NoSpaceError`, whose message is ``no space left on device: PATH`` with PATH the file the user asked
for (not its temporary name); what was complete stays as it was: the atomic writes of :mod:`plants.files`
leave the earlier file, and :func:`append` leaves a log with whole lines only. Nothing here imports torch.
"""

from __future__ import annotations

import errno
import os
from contextlib import contextmanager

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

