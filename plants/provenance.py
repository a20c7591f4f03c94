"""Versions for metadata: which code made a recording, a checkpoint or a report."""

from __future__ import annotations

import importlib
import platform
from importlib import metadata

ABSENT = "absent"
"""The version of a package that is not installed."""


def version(package: str) -> str:
    """The installed version of ``package``: 'python' (the interpreter), a distribution's name as pip knows it
    ('rerun-sdk', 'protobuf'), or a module without a distribution of that name ('plants', 'worldmodel'), read
    from its ``__version__``; :data:`ABSENT` where there is none."""
    if package == "python":
        return platform.python_version()
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        pass
    try:
        return str(importlib.import_module(package).__version__)
    except (ImportError, AttributeError):
        return ABSENT


def versions(*packages: str) -> dict[str, str]:
    """{package: :func:`version`} in the order given, e.g. ``versions("worldmodel", "torch", "numpy", "python")``."""
    return {p: version(p) for p in packages}
