"""Range checks of the configuration dataclasses' fields (their ``__post_init__``): one
helper per kind of range, each with one message shape, ``what`` prefixed to the field's
name (``'DecNet '``) and ``error`` the exception raised (ValueError or a subclass)."""

from __future__ import annotations

import math


def _is_number(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float))


def positive_ints(obj, names, what: str = '', error=ValueError):
    """Each field an int > 0 (a bool is not one)."""
    for n in names:
        v = getattr(obj, n)
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise error(f'{what}{n} must be a positive integer, got {v!r}')


def int_at_least(obj, name: str, lo: int, what: str = '', integral: bool = False,
                 error=ValueError):
    """The field an int >= lo (``integral``: any number with an integer value)."""
    v = getattr(obj, name)
    if integral:
        bad = not _is_number(v) or not math.isfinite(v) or int(v) != v
    else:
        bad = isinstance(v, bool) or not isinstance(v, int)
    if bad or v < lo:
        raise error(f'{what}{name} must be an integer >= {lo}, got {v!r}')


def int_within(obj, name: str, lo: int, hi: int, note: str = '', error=ValueError):
    """The field a number with an integer value in lo .. hi."""
    v = getattr(obj, name)
    if not _is_number(v) or not math.isfinite(v) or int(v) != v or not lo <= v <= hi:
        raise error(f'{name} must be an integer in {lo} .. {hi}{note}, got {v!r}')


def above(obj, names, lo: float = 0.0, what: str = '', say: str = '',
          finite: bool = False, error=ValueError):
    """Each field > lo (``finite``: and finite); ``say``: the range in words (default
    '> lo')."""
    for n in names:
        v = getattr(obj, n)
        if not (v > lo) or (finite and not math.isfinite(v)):
            raise error(f'{what}{n} must be {say or f"> {lo:g}"}, got {v!r}')


def at_least(obj, names, lo: float, finite: bool = False, error=ValueError):
    """Each field >= lo (``finite``: and finite)."""
    for n in names:
        v = getattr(obj, n)
        if not (v >= lo) or (finite and not math.isfinite(v)):
            raise error(f'{n} must be >= {lo:g}, got {v!r}')


def within(obj, name: str, lo: float, hi: float, unit: str = '', say: str = 'in',
           error=ValueError):
    """The field a finite number in lo .. hi (a bool is not one)."""
    v = getattr(obj, name)
    if not _is_number(v) or not (math.isfinite(v) and lo <= v <= hi):
        raise error(f'{name} must be {say} {lo:g} .. {hi:g}{unit}, got {v!r}')


def one_of(obj, name: str, choices, what: str = '', error=ValueError):
    """The field one of ``choices``."""
    v = getattr(obj, name)
    if v not in choices:
        raise error(f'{what}{name} must be one of {", ".join(choices)}, got {v!r}')
