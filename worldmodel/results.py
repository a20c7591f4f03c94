"""Measured results in docs/results.md: every script that measures something writes its own named section.

A section is the text between two marker lines, which the file keeps wherever they are::

    <!-- results:NAME -->
    _Measured on CPU MODEL, DATE, by `COMMAND`._

    BODY
    <!-- /results:NAME -->

:func:`write_section` replaces one section's text (or appends the section where the file has none) and leaves the
rest of the file as it was, byte for byte. Scripts call it only when asked to (their ``--results`` flag, see
:func:`add_flag`), so tests and CI never rewrite docs/results.md. Only the standard library is imported: the
benchmarks of ``plants/`` use it without loading torch.
"""

from __future__ import annotations

import argparse
import datetime
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

from plants.files import write_text_atomic

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results.md"
"""The project's results file (in a source checkout)."""

NAME = re.compile(r"[a-z0-9][a-z0-9-]*")
"""Section names: lower case, digits and hyphens (they sit inside HTML comments)."""

HEADER = ("# Measured results\n\nWritten by the scripts that measure them (their `--results` flag); "
          "the targets are in the README.\n")
"""The start of a results file that does not exist yet."""


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo, else from ``lscpu``; "unknown" where neither says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and value.strip():
                return value.strip()
    except OSError:
        pass
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    for line in out.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "Model name" and value.strip():
            return value.strip()
    return "unknown"


def command_line(argv: list[str] | None = None) -> str:
    """The command that is running, as a user would type it: ``python SCRIPT ARGS`` with SCRIPT relative to the
    working folder where it lies below it."""
    argv = list(sys.argv if argv is None else argv)
    if argv and argv[0].endswith(".py"):
        script = Path(argv[0]).resolve()
        try:
            argv[0] = str(script.relative_to(Path.cwd()))
        except ValueError:
            argv[0] = str(script)
        argv.insert(0, "python")
    return shlex.join(argv)


def heading(command: str, cpu: str | None = None, date: str | None = None) -> str:
    """The line that opens every section: CPU model (``cpu_model()`` by default), date (today, ISO) and command."""
    cpu = cpu_model() if cpu is None else cpu
    date = datetime.date.today().isoformat() if date is None else date
    return f"_Measured on {cpu} ({os.cpu_count()} CPUs), {date}, by `{command}`._"


def markers(name: str) -> tuple[str, str]:
    """The opening and closing marker lines of section ``name``."""
    if not NAME.fullmatch(name):
        raise ValueError(f"section names are lower case, digits and hyphens, got {name!r}")
    return f"<!-- results:{name} -->", f"<!-- /results:{name} -->"


def replace_section(text: str, name: str, body: str) -> str:
    """``text`` with section ``name`` holding ``body`` (which should begin with a :func:`heading` line): the text
    between its markers replaced, or the section appended at the end. Raises ValueError where the markers are
    not one opening line followed by one closing line."""
    start, end = markers(name)
    lines = text.splitlines(keepends=True)
    opens = [i for i, ln in enumerate(lines) if ln.strip() == start]
    closes = [i for i, ln in enumerate(lines) if ln.strip() == end]
    block = f"{start}\n{body.strip()}\n{end}\n"
    if not opens and not closes:
        return text + ("" if not text or text.endswith("\n\n") else "\n" if text.endswith("\n") else "\n\n") + block
    if len(opens) != 1 or len(closes) != 1 or closes[0] < opens[0]:
        raise ValueError(f"section {name!r}: expected one {start!r} line followed by one {end!r} line")
    return "".join(lines[:opens[0]]) + block + "".join(lines[closes[0] + 1:])


def write_section(name: str, body: str, path: str | os.PathLike = RESULTS, command: str | None = None,
                  cpu: str | None = None, date: str | None = None) -> Path:
    """Write ``body`` (markdown: a table, a short paragraph) into section ``name`` of the results file at
    ``path``, under a heading line with the CPU model, the date and ``command`` (default: this process's command
    line). The file is replaced atomically (a temporary name in the same folder, then one rename): a reader sees
    the old file or the new one. Creates the file (and its folder) where missing. Returns the path."""
    path = Path(path)
    old = path.read_text() if path.exists() else HEADER
    text = replace_section(old, name, heading(command or command_line(), cpu, date) + "\n\n" + body.strip())
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, text)
    return path


def table(header: list[str], rows: list[list]) -> str:
    """A markdown table; cells are written with str()."""
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


def code(text: str) -> str:
    """Plain-text output (a script's printed table) as a fenced block."""
    return "```\n" + text.strip("\n") + "\n```"


def add_flag(parser: argparse.ArgumentParser) -> None:
    """``--results [FILE]``: also write the measured table to its section of FILE (default docs/results.md).
    Off unless given, so a test or CI run never rewrites the results file."""
    parser.add_argument("--results", nargs="?", type=Path, const=RESULTS, default=None, metavar="FILE",
                        help=f"also write the table to its section of FILE (default {RESULTS.parent.name}/"
                             f"{RESULTS.name}); off unless given")
