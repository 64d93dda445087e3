"""argparse value types shared by the ``anc`` commands (clear errors for bad numbers)."""

from __future__ import annotations

import argparse
import math


def finite_float(v: str) -> float:
    try:
        f = float(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f'not a number: {v!r}') from None
    if math.isnan(f):
        raise argparse.ArgumentTypeError('NaN is not allowed')
    return f


def positive_float(v: str) -> float:
    f = finite_float(v)
    if not math.isfinite(f) or f <= 0:
        raise argparse.ArgumentTypeError(f'must be a positive number, got {v!r}')
    return f


def positive_int(v: str) -> int:
    try:
        i = int(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f'not an integer: {v!r}') from None
    if i <= 0:
        raise argparse.ArgumentTypeError(f'must be a positive integer, got {v!r}')
    return i
