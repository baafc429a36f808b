"""Argument types for the `muscleik` command: every number on the command line is checked by
argparse itself, so `nan`, `inf` or a negative count is a usage error naming the option (exit
status 2), never a traceback later in the work."""

from __future__ import annotations

import argparse
import math


def _float(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return x


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None


def finite_float(text: str) -> float:
    """Any finite number."""
    return _float(text)


def positive_float(text: str) -> float:
    """A finite number > 0."""
    x = _float(text)
    if x <= 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return x


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    x = _float(text)
    if x < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return x


def positive_int(text: str) -> int:
    """A whole number >= 1."""
    n = _int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return n


def non_negative_int(text: str) -> int:
    """A whole number >= 0."""
    n = _int(text)
    if n < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}")
    return n


def any_int(text: str) -> int:
    """Any whole number (e.g. a random seed)."""
    return _int(text)


CHECKED = (finite_float, positive_float, non_negative_float, positive_int, non_negative_int, any_int)
