"""Argument types for the command lines (`formation cmd`, the benchmarks).

A value out of range is refused by argparse before anything starts (its usage line, then `error: argument
--vehicles: must be >= 1, got 0`, exit 2), as a bad number already was: never a traceback from deep inside a
run, and never a run that quietly measures nothing (`--duration -1`, `--runs 0`).
"""

from __future__ import annotations

import argparse
import math


def _number(kind, text: str):
    try:
        v = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, got {text!r}") \
            from None
    if kind is float and not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return v


def at_least(lo, kind=int, hi=None):
    """An argparse type: a `kind` number >= lo (and <= hi when given)."""

    def parse(text: str):
        v = _number(kind, text)
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"must be {lo:g}..{hi:g}, got {text}" if hi is not None
                                             else f"must be >= {lo:g}, got {text}")
        return v

    parse.__name__ = kind.__name__  # argparse names the type in its own messages
    return parse


def positive(hi=None):
    """An argparse type: a float > 0 (and <= hi when given)."""

    def parse(text: str):
        v = _number(float, text)
        if not v > 0.0 or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"must be in (0, {hi:g}], got {text}" if hi is not None
                                             else f"must be > 0, got {text}")
        return v

    parse.__name__ = "float"
    return parse


def names(allowed):
    """An argparse type: a comma-separated subset of `allowed` (at least one), as a set."""

    def parse(text: str) -> set[str]:
        got = {x.strip() for x in text.split(",") if x.strip()}
        bad = sorted(got - set(allowed))
        if bad or not got:
            raise argparse.ArgumentTypeError(f"expected a comma-separated subset of {','.join(allowed)}, got "
                                             f"{text!r}")
        return got

    parse.__name__ = "names"
    return parse
