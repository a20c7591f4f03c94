"""One writer per output folder: an advisory lock on ``FOLDER/.lock``, held while a command writes there (for a
command that writes one file, ``FOLDER/.NAME.lock`` beside it).

:func:`hold` takes ``fcntl.flock`` on the lock file and writes the holder into it (PID, command, start time), so
that a second writer is refused with a message that names the first: "runs/x is in use by worldmodel train (PID
1234, since 22:10); wait for it or choose another --out". The operating system drops the lock with the process,
so a writer killed outright (kill -9) leaves no stale lock, only the file, which the next holder reuses. The file
is removed when the holder releases it; readers never see it (recordings are found as ``*.mcap``, and .gitignore
lists ``.lock`` and ``.*.lock``).

The shards of one campaign (``simulate --shard i/n``, the tasks of a job array) write disjoint files into one
folder at the same time: they hold the lock shared, each with the campaign's key, and a shard of another campaign
is refused. Any exclusive holder excludes them, and they exclude it.

On a file system without locks (some network mounts), :func:`hold` says so on stderr and goes on unlocked.
"""

from __future__ import annotations

import errno
import json
import os
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from .files import pid_alive

try:
    import fcntl
except ImportError:  # not POSIX: no locks
    fcntl = None

FILENAME = ".lock"


class FolderInUse(RuntimeError):
    """Another live process holds the folder; the message names it (exit status 1)."""


def program() -> str:
    """This process as a user would name it: ``worldmodel train``, or the script's name."""
    argv = sys.argv or [""]
    path = Path(argv[0])
    name = path.name
    if name == "__main__.py":  # python -m PACKAGE
        parts = [p for p in path.parent.parts if p not in ("cli",)]
        name = parts[-1] if parts else "python"
    if name == "worldmodel" and len(argv) > 1 and not argv[1].startswith("-"):
        return f"worldmodel {argv[1]}"
    return name or "python"


def _record(label: str, key: str | None) -> dict:
    return {"pid": os.getpid(), "command": label, "argv": sys.argv, "since": time.time(), "key": key}


def _records(fd: int) -> list[dict]:
    """The holders written in the lock file (one JSON object a line), oldest first; unreadable lines left out."""
    os.lseek(fd, 0, os.SEEK_SET)
    chunks = []
    while block := os.read(fd, 65536):
        chunks.append(block)
    out = []
    for line in b"".join(chunks).decode("utf-8", "replace").splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict) and isinstance(rec.get("pid"), int):
            out.append(rec)
    return out


def describe(rec: dict) -> str:
    """'worldmodel train (PID 1234, since 22:10)' (with the date when it is not today)."""
    start = time.localtime(rec.get("since", 0))
    today = time.localtime()[:3] == start[:3]
    since = time.strftime("%H:%M" if today else "%Y-%m-%d %H:%M", start)
    return f"{rec.get('command') or 'another process'} (PID {rec['pid']}, since {since})"


def holders(folder: str | os.PathLike) -> list[dict]:
    """The live processes the lock file of ``folder`` names (without taking the lock; [] when there is none)."""
    try:
        fd = os.open(Path(folder) / FILENAME, os.O_RDONLY)
    except OSError:
        return []
    try:
        return [r for r in _records(fd) if pid_alive(r["pid"])]
    finally:
        os.close(fd)


def _first_key(fd: int) -> str | None:
    """The campaign key of the first holder written in the lock file (the shards' campaign)."""
    return next((r.get("key") for r in _records(fd)), None)


def _refusal(target: Path, fd: int, why: str = "") -> FolderInUse:
    live = [r for r in _records(fd) if pid_alive(r["pid"])]
    who = describe(live[-1]) if live else "another process"
    more = f" and {len(live) - 1} more" if len(live) > 1 else ""
    return FolderInUse(f"{target} is in use by {who}{more}{why}; wait for it or choose another --out")


def _same_file(fd: int, path: Path) -> bool:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    own = os.fstat(fd)
    return (st.st_ino, st.st_dev) == (own.st_ino, own.st_dev)


def _unsupported(exc: OSError) -> bool:
    return exc.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS)


def _write(fd: int, rec: dict, append: bool) -> None:
    if not append:
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
    else:
        os.lseek(fd, 0, os.SEEK_END)
    os.write(fd, (json.dumps(rec) + "\n").encode())


def _acquire(path: Path, target: Path, label: str, key: str | None) -> int | None:
    """The open, locked lock file ``path`` of ``target``; None where locks are not supported. Raises FolderInUse."""
    for _ in range(100):  # the file can be removed by a releasing holder between open and flock: open again
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                exclusive = True
            except BlockingIOError:
                if key is None:
                    if not _same_file(fd, path):
                        continue
                    raise _refusal(target, fd) from None
                exclusive = False
            if not exclusive:  # a shard: join the shard holders of the same campaign
                try:
                    fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
                except BlockingIOError:
                    if not _same_file(fd, path):
                        continue
                    raise _refusal(target, fd) from None
            if not _same_file(fd, path):
                continue
            if not exclusive and _first_key(fd) not in (None, key):
                raise _refusal(target, fd, " (shards of another campaign)")
            _write(fd, _record(label, key), append=not exclusive)
            if key is not None and exclusive:  # the first shard: keep it shared from here on
                fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
                if _first_key(fd) != key:  # another campaign's shard came in while it was turned
                    raise _refusal(target, fd, " (shards of another campaign)")
            result, fd = fd, None
            return result
        except BlockingIOError:  # an exclusive holder came in while the first shard turned its lock shared
            raise _refusal(target, fd) from None
        except OSError as exc:
            if _unsupported(exc):
                return None
            raise
        finally:
            if fd is not None:
                os.close(fd)
    raise FolderInUse(f"{target}: the lock file {path} keeps changing; another process is taking it")


def _release(path: Path, fd: int) -> None:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # the last holder (or the only one) removes the file
        if _same_file(fd, path):
            path.unlink()
    except OSError:
        pass
    finally:
        os.close(fd)


@contextmanager
def hold(target: str | os.PathLike, label: str | None = None, shared_key: str | None = None,
         one_file: bool = False) -> Iterator[Path]:
    """Hold the folder ``target`` (made if missing) for writing for the duration; yields it. one_file: ``target``
    is a file this writes (alone): hold that file, by ``.NAME.lock`` in its folder.

    label: how the refusal names this process (default :func:`program`). shared_key: hold it shared with other
    holders of the same key (shards of one campaign). Raises FolderInUse when another live process holds it,
    FileExistsError when a folder ``target`` is a file. A folder this made and left empty is removed on release.
    """
    target = Path(target)
    folder = target.parent if one_file else target
    for above in (folder, *folder.parents):  # the nearest that exists must be a folder (a file: one clear line)
        if above.exists():
            if not above.is_dir():
                raise FileExistsError(f"{above} exists and is not a folder")
            break
    made = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / (f".{target.name}.lock" if one_file else FILENAME)
    fd = None
    try:
        if fcntl is not None:
            fd = _acquire(path, target, label or program(), shared_key)
        if fd is None:
            print(f"warning: {target} cannot be locked on this file system; nothing keeps a second writer out",
                  file=sys.stderr)
        yield target
    finally:
        if fd is not None:
            _release(path, fd)
        if made:
            try:
                folder.rmdir()
            except OSError:  # not empty
                pass
