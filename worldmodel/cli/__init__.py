"""The ``worldmodel`` command: one subcommand per user task, one module each.

A command's module defines ``add_<name>(sub)`` (its flags) and ``cmd_<name>(args)`` (parse the flags into a
config, call the library, print); :mod:`.args` holds what they parse with. Usage errors exit 2 with one line on
stderr; data errors (bad files, existing outputs) exit 1 with one line; Ctrl-C exits 130 and keeps every
recording that was complete.

- ``__main__``: ``python -m worldmodel.cli``
- ``args``: argparse types, UsageError, the parser
- ``simulate``: ``simulate``: a reactor or MuJoCo campaign, one MCAP file per run
- ``info``: ``info``: describe recordings
- ``train``: ``train``: train a world model on recordings
- ``evaluate``: ``evaluate``: open-loop prediction against baselines (metrics.json)
- ``rollout``: ``rollout`` and ``whatif``: forecasts and counterfactuals as Rerun files
- ``monitor``: ``monitor``: score runs as they arrive, calibrated alarms
- ``explore``: ``explore``: the workbench loop
- ``bench``: ``bench``: time the standard work
- ``demo``: ``demo``: the whole pipeline on small defaults
"""

from __future__ import annotations

import argparse
import importlib
import sys

from worldmodel import __version__

from .args import Parser, UsageError

MODULES = {"simulate": "simulate", "info": "info", "train": "train", "evaluate": "evaluate", "rollout": "rollout",
           "whatif": "rollout", "monitor": "monitor", "explore": "explore", "demo": "demo", "bench": "bench"}
"""Subcommand -> its module, in the order ``--help`` lists them. A command's module is imported when the parser
is built; what it runs imports the heavy libraries (torch is slow to load) only when it runs."""


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="worldmodel", description="World models for scientific monitoring: simulate plants into "
                                                   "MCAP logs, train world models on them, evaluate them against "
                                                   "baselines, write Rerun rollouts, monitor runs for faults.")
    parser.add_argument("--version", action="version", version=f"worldmodel {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for name, module in MODULES.items():
        getattr(importlib.import_module(f".{module}", __package__), f"add_{name}")(sub)
    return parser


def _command(name: str):
    def run(args) -> int:
        return getattr(importlib.import_module(f".{MODULES[name]}", __package__), f"cmd_{name}")(args)
    return run


COMMANDS = {name: _command(name) for name in MODULES}


def _message(exc: Exception) -> str:
    """The one line of an error: an operating-system error as 'no space left on device: PATH' (its errno and
    quotes left out), anything else as its text."""
    if type(exc) in (OSError, FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError) \
            and exc.strerror:
        text = exc.strerror[0].lower() + exc.strerror[1:]
        return f"{text}: {exc.filename}" if exc.filename is not None else text
    return str(exc)


def main(argv: list[str] | None = None) -> int:
    from plants.recording import RecordingError

    from worldmodel.errors import CheckpointError, DataError, TrainError

    try:
        args = build_parser().parse_args(argv)
        if args.command is None:
            raise UsageError("worldmodel: error: a command is needed: " + ", ".join(COMMANDS)
                             + " (see 'worldmodel --help')")
        return COMMANDS[args.command](args)
    except UsageError as exc:
        print(exc, file=sys.stderr)
        return 2
    except (RecordingError, DataError, TrainError, CheckpointError, FileExistsError, ValueError, OSError,
            RuntimeError) as exc:
        print(f"worldmodel: error: {_message(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("worldmodel: interrupted; recordings that were complete are kept", file=sys.stderr)
        return 130
