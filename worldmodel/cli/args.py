"""What every ``worldmodel`` subcommand parses with: the parser, the usage error, and checked argument types.

A usage error is one line on stderr and exit status 2 (``worldmodel.cli.main`` reports it). Nothing here imports
torch: the parser is built for every command, ``--help`` included.
"""

from __future__ import annotations

import argparse


class UsageError(Exception):
    """Bad command-line usage: reported in one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line, not argparse's usage block."""

    def error(self, message: str):
        raise UsageError(f"{self.prog}: error: {message} (see '{self.prog} --help')")


def usage_error(command: str, message: str) -> UsageError:
    """The usage error of ``worldmodel COMMAND`` for flags that are fine alone but not together."""
    return UsageError(f"worldmodel {command}: error: {message} (see 'worldmodel {command} --help')")


def checked(convert, ok, expected: str):
    """An argparse type: convert the text, then check the value; errors name what was expected. Write ``ok`` as
    comparisons that NaN fails (``0 <= v``, not ``not v < 0``) and with an upper end that infinity fails."""
    def parse(text: str):
        try:
            value = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if not ok(value):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text}")
        return value
    return parse


positive_int = checked(int, lambda v: v >= 1, "a positive integer")
nonneg_int = checked(int, lambda v: v >= 0, "an integer >= 0")
positive_float = checked(float, lambda v: 0 < v < float("inf"), "a positive number")
fraction = checked(float, lambda v: 0 <= v <= 1, "a number within 0-1")
open_fraction = checked(float, lambda v: 0 < v < 1, "a number between 0 and 1, both excluded")
nonneg_float = checked(float, lambda v: 0 <= v < float("inf"), "a number >= 0")


def shard(text: str) -> tuple[int, int]:
    """'i/n' -> (i, n) with 0 <= i < n: the share of a campaign one job of a job array simulates."""
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected i/n such as 0/4, got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise argparse.ArgumentTypeError(f"expected i/n with 0 <= i < n, got {text}")
    return i, n


def device(text: str) -> str:
    """A torch device the commands run on: cpu, cuda or cuda:N (whether CUDA is there is checked when used)."""
    if text not in ("cpu", "cuda") and not text.startswith("cuda:"):
        raise argparse.ArgumentTypeError(f"must be cpu or cuda, got {text!r}")
    return text


DEVICE_HELP = "cpu (default) or cuda"
