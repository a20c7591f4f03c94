"""Progress bars: the one look every command and script shares (tqdm on stderr, as wide as the terminal).

A bar appears only after ``DELAY_S`` seconds, so a command that fails its checks or finishes at once prints none.
tqdm is imported when a bar is made, not with this module: the CLI's parser starts without it.
"""

from __future__ import annotations

import sys

DELAY_S = 1.0
"""Seconds before a bar first shows."""


def bar(iterable=None, *, total: int | None = None, desc: str | None = None, unit: str = "it", quiet: bool = False,
        **overrides):
    """A tqdm bar over ``iterable`` (or counting to ``total``, None: unknown) labelled ``desc``, counting ``unit``;
    ``quiet``: none at all (updates still work). ``overrides``: any other tqdm option, or a different default
    (``delay=0`` to show at once)."""
    from tqdm import tqdm

    options = {"file": sys.stderr, "dynamic_ncols": True, "delay": DELAY_S, **overrides}
    return tqdm(iterable, total=total, desc=desc, unit=unit, disable=quiet, **options)
