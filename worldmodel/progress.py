"""Progress bars: the one look every command and script shares (tqdm on stderr).

On a terminal, a bar as wide as the terminal, redrawn in place. Off a terminal (a log file, a pipe, CI, ``nohup``),
a plain line now and then instead: one every ``LINE_INTERVAL_S`` seconds (``$WORLDMODEL_PROGRESS_SECONDS`` sets
another interval) and the last one when the work ends, each a whole line without carriage returns or a bar.
A bar appears only after ``DELAY_S`` seconds, so a command that fails its checks or finishes at once prints none.
tqdm is imported when a bar is made, not with this module: the CLI's parser starts without it.
"""

from __future__ import annotations

import os
import re
import sys

DELAY_S = 1.0
"""Seconds before a bar first shows."""
LINE_INTERVAL_S = 20.0
"""Off a terminal: seconds between progress lines (a few a minute)."""
INTERVAL_ENV = "WORLDMODEL_PROGRESS_SECONDS"
LINE_FORMAT = "{desc}: {n_fmt}/{total_fmt} {unit} [{elapsed}<{remaining}, {rate_fmt}{postfix}]"
_CONTROL = re.compile(r"\r|\x1b\[[0-9;]*[A-Za-z]")


def bar(iterable=None, *, total: int | None = None, desc: str | None = None, unit: str = "it", quiet: bool = False,
        **overrides):
    """A tqdm bar over ``iterable`` (or counting to ``total``, None: unknown) labelled ``desc``, counting ``unit``;
    ``quiet``: none at all (updates still work). ``overrides``: any other tqdm option, or a different default
    (``delay=0`` to show at once)."""
    from tqdm import tqdm

    options = {"file": sys.stderr, "dynamic_ncols": True, "delay": DELAY_S, **overrides}
    if not quiet and not _terminal(options["file"]):
        every = line_interval()
        options.update(file=Lines(options["file"]), mininterval=every, maxinterval=max(every, 1.0), miniters=1,
                       dynamic_ncols=False, bar_format=LINE_FORMAT)
    return tqdm(iterable, total=total, desc=desc, unit=unit, disable=quiet, **options)


def line_interval() -> float:
    """Seconds between progress lines off a terminal: ``$WORLDMODEL_PROGRESS_SECONDS``, else ``LINE_INTERVAL_S``."""
    try:
        return max(0.0, float(os.environ.get(INTERVAL_ENV, LINE_INTERVAL_S)))
    except ValueError:
        return LINE_INTERVAL_S


def _terminal(f) -> bool:
    try:
        return bool(f.isatty())
    except (AttributeError, ValueError, OSError):
        return False


class Lines:
    """A file for tqdm off a terminal: every redraw becomes one plain line (its carriage returns, cursor moves and
    padding dropped; a redraw that repeats the last line and tqdm's blank clearing writes are left out)."""

    def __init__(self, f):
        self.f, self.last = f, None

    def write(self, s: str) -> None:
        text = _CONTROL.sub("", s).rstrip()
        if text and text != self.last:
            self.f.write(text + "\n")
            self.last = text

    def flush(self) -> None:
        self.f.flush()
