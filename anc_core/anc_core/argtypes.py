"""argparse value types shared by the ``anc`` commands (clear errors for bad numbers, an
``--out`` that can be made), and the nearest valid name for a misspelled one."""

from __future__ import annotations

import argparse
import difflib
import math
import os
import pathlib


def did_you_mean(name, valid) -> str:
    """`` (did you mean 'X'?)`` for the valid name nearest to ``name``, or ''."""
    near = difflib.get_close_matches(str(name), [str(v) for v in valid], n=1)
    return f' (did you mean {near[0]!r}?)' if near else ''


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


def int_in(lo: int, hi: int):
    """An integer in lo..hi (the range is in the message)."""
    def parse(v: str) -> int:
        try:
            i = int(v)
        except ValueError:
            raise argparse.ArgumentTypeError(f'not an integer: {v!r} (range {lo}..{hi})') \
                from None
        if not lo <= i <= hi:
            raise argparse.ArgumentTypeError(f'{v} is out of range {lo}..{hi}')
        return i
    parse.__name__ = f'integer in {lo}..{hi}'
    return parse


def float_in(lo: float, hi: float, open_lo: bool = False):
    """A finite number in [lo, hi] (or (lo, hi] with ``open_lo``)."""
    def parse(v: str) -> float:
        f = finite_float(v)
        if not (lo < f if open_lo else lo <= f) or not f <= hi:
            raise argparse.ArgumentTypeError(
                f'{v} is out of range {"(" if open_lo else "["}{lo:g}, {hi:g}]')
        return f
    parse.__name__ = f'number in {lo:g}..{hi:g}'
    return parse


MAX_SECONDS = 86400.0  # one day of session
SEED = int_in(0, 2 ** 32 - 1)


def check_out_dir(path) -> pathlib.Path:
    """``--out`` as a directory that can be made: ValueError if it exists as something
    else or nothing above it can be written. Nothing is created (commands make it when
    their work is done, so that a refused or failed command leaves no --out)."""
    out = pathlib.Path(path)
    if out.exists() and not out.is_dir():
        raise ValueError(f'--out {out}: exists and is not a directory')
    parent = next((q for q in out.absolute().parents if q.exists()), None)
    if not out.exists() and (parent is None or not parent.is_dir()
                             or not os.access(parent, os.W_OK | os.X_OK)):
        raise ValueError(f'--out {out}: cannot create it ({parent} is not a writable '
                         f'directory)')
    return out
