"""The worker pool of the plant campaigns (reactor and MuJoCo): run files, shards, chunks, worker processes and a
Ctrl-C that waits for the end of a sample.

Run ``i`` of a campaign is written to ``run-{i:05d}.mcap`` (:func:`run_path`). ``shard=(i, n)`` keeps only the runs
whose index is i modulo n (:func:`shard_indices`), so a cluster job array of n tasks writes disjoint files into one
folder. The runs are split into chunks (:func:`chunks`) that :func:`run_chunks` hands to spawned worker processes,
which stop between runs when told to (:func:`check_stop`) and die with the process that started them; since
every run depends only on (seed, index), the files are the same whatever the worker count, chunking or sharding.
The output folder itself (lock, existing files, ``--resume``): :mod:`plants.campaign_files`.
"""

from __future__ import annotations

import ctypes
import math
import os
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from multiprocessing import get_context
from pathlib import Path


def run_path(out_dir: str | os.PathLike, index: int) -> Path:
    """The file of run ``index``: ``out_dir/run-{index:05d}.mcap``."""
    return Path(out_dir) / f"run-{index:05d}.mcap"


def shard_indices(runs: int, shard: tuple[int, int] = (0, 1)) -> list[int]:
    """The run indices of shard ``(i, n)`` of a campaign of ``runs``: i, i + n, i + 2n, ... below runs."""
    i, n = shard
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"shard must be i/n with 0 <= i < n, got {i}/{n}")
    return list(range(i, runs, n))


def chunks(indices: list[int], workers: int, size: int | None = None, max_size: int = 100) -> list[list[int]]:
    """``indices`` in consecutive chunks of ``size`` runs; by default about four chunks per worker, at most
    ``max_size`` runs each (at least one)."""
    if size is None:
        size = max(1, min(max_size, math.ceil(len(indices) / max(1, 4 * workers))))
    return [indices[i:i + size] for i in range(0, len(indices), size)]


def run_chunks(work, tasks: list[list[int]], workers: int, progress=None) -> list[dict]:
    """Run ``work(task) -> summaries`` for every task, here or in spawned worker processes; sorted summaries.

    work must be picklable (a module-level function, or a functools.partial of one); in a worker it calls
    :func:`check_stop` before each run. progress: optional callable(n_runs_done). On any error or Ctrl-C the
    pending tasks are cancelled and the workers stop before their next run (the run they are simulating is not
    written); files the finished runs wrote stay (each one is written atomically). The workers ignore Ctrl-C
    themselves (this process tells them to stop) and die with this process, even when it is killed outright.
    """
    summaries: list[dict] = []
    if workers <= 1:
        for task in tasks:
            result = work(task)
            summaries += result
            if progress:
                progress(len(result))
        return sorted(summaries, key=lambda s: s["index"])
    ctx = get_context("spawn")
    stop = ctx.Event()
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_start_worker,
                             initargs=(stop, os.getpid())) as pool:
        try:
            with _sigint_ignored():  # the workers are spawned here: they start with Ctrl-C ignored
                futures = [pool.submit(work, task) for task in tasks]
            for fut in as_completed(futures):
                result = fut.result()
                summaries += result
                if progress:
                    progress(len(result))
        except BaseException:
            stop.set()
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    return sorted(summaries, key=lambda s: s["index"])


class Stopped(Exception):
    """Raised in a worker by :func:`check_stop` once the campaign is stopping."""


_STOP = None
"""In a worker process: the Event that the parent sets to stop the campaign."""


def check_stop() -> None:
    """In a worker: raise Stopped if the campaign is stopping (an error elsewhere, or Ctrl-C). Here: nothing."""
    if _STOP is not None and _STOP.is_set():
        raise Stopped("the campaign is stopping")


def _start_worker(stop, parent: int) -> None:
    global _STOP
    _STOP = stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent(parent)


def die_with_parent(parent: int) -> None:
    """End this process as soon as process ``parent`` (which started it) ends, however it ends: Linux's
    parent-death signal (SIGKILL), elsewhere a thread that polls the parent's PID twice a second."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0:
                if os.getppid() != parent:  # it ended before the signal was asked for
                    os._exit(1)
                return
        except (OSError, AttributeError):
            pass
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True, name="watch-parent").start()


_PR_SET_PDEATHSIG = 1


def _watch_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(0.5)
    os._exit(1)


@contextmanager
def _sigint_ignored():
    try:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


class _Flag:
    def __init__(self) -> None:
        self.set = False

    def __bool__(self) -> bool:
        return self.set


@contextmanager
def deferred_interrupt(defer: bool = True):
    """A flag that Ctrl-C (SIGINT) sets instead of raising, for the duration, so that a live recorder stops
    between samples and finishes its file. With ``defer`` False, or off the main thread (where no handler can be
    installed), SIGINT raises as usual and the flag stays unset."""
    flag = _Flag()
    if not defer:
        yield flag
        return
    try:
        previous = signal.signal(signal.SIGINT, lambda signum, frame: setattr(flag, "set", True))
    except ValueError:  # not the main thread
        yield flag
        return
    try:
        yield flag
    finally:
        signal.signal(signal.SIGINT, previous)
