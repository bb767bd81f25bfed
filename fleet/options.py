"""Command-line building blocks shared by the CLI, the launcher and every fleet process.

Value types for argparse (a bad number exits 2 with a clear message instead of starting a
run that cannot work), the :class:`Many` list action, and :func:`option_words`, which
writes the command lines of child processes. It sits at the bottom of ``fleet/``: it
imports nothing else from the package.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from typing import Any

from world.grid import Cell

TOKEN_ENV = "FLEET_TOKEN"  # the dashboard's kill/add token: the environment keeps it out of ps listings


def parse_cell(text: str) -> Cell:
    """``"60,60"`` -> (60, 60)."""
    try:
        r, c = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ROW,COL (two integers), got {text!r}") from None
    return r, c


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def _float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text}")
    return v


def positive_int(text: str) -> int:
    """An integer >= 1 (counts, sizes)."""
    v = _int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return v


def nonnegative_int(text: str) -> int:
    """An integer >= 0 (ids, seeds, limits where 0 means none or derived)."""
    v = _int(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text}")
    return v


def nonnegative_float(text: str) -> float:
    """A finite number >= 0 (distances, speeds, durations where 0 means off)."""
    v = _float(text)
    if v < 0.0:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text}")
    return v


def positive_float(text: str) -> float:
    """A finite number > 0 (periods, timeouts, learning rates)."""
    v = _float(text)
    if v <= 0.0:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text}")
    return v


def probability(text: str) -> float:
    """A number in [0, 1]."""
    v = _float(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1], got {text}")
    return v


def port(text: str) -> int:
    """A TCP port to serve on, 1-65535."""
    v = _int(text)
    if not 1 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"expected a TCP port in 1..65535, got {text}")
    return v


class Many(argparse.Action):
    """``nargs="+"`` that also adds up over repeats: ``--connect A B`` and ``--connect=A --connect=B`` both give
    ``[A, B]``, and the first use replaces the default.

    Generated command lines use the second form: only ``--opt=value`` keeps a value that starts with '-'
    from being read as an option.
    """

    def __init__(self, option_strings: Sequence[str], dest: str, nargs: str = "+", **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=nargs, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        current = getattr(namespace, self.dest, None)
        before = [] if current is None or current is self.default else list(current)
        setattr(namespace, self.dest, [*before, *values])


def option_words(**options: object) -> list[str]:
    """Command-line words for a child process, in the order given (``policy_name`` -> ``--policy-name``).

    Every value is written as ``--name=value``, so a run name, a path or a negative number that starts with
    '-' can never be mistaken for an option; a list gives one such word per item (the receiving option uses
    :class:`Many`); ``True`` gives a bare flag; ``None`` and ``False`` give nothing.
    """
    words: list[str] = []
    for name, value in options.items():
        flag = "--" + name.replace("_", "-")
        if value is None or value is False:
            continue
        if value is True:
            words.append(flag)
        elif isinstance(value, list | tuple):
            words += [f"{flag}={v}" for v in value]
        else:
            words.append(f"{flag}={value}")
    return words
