"""Progress bars (tqdm) that do not flood a log: on a terminal they redraw as tqdm does;
when stderr is a file or a pipe they write a line at most every ``LOG_INTERVAL_S``."""

from __future__ import annotations

import sys

LOG_INTERVAL_S = 30.0


def progress_bar(*args, **kw):
    """``tqdm.tqdm(*args, **kw)``, with ``mininterval`` LOG_INTERVAL_S off a terminal."""
    from tqdm import tqdm

    stream = kw.get('file') or sys.stderr
    if not kw.get('disable') and not getattr(stream, 'isatty', lambda: False)():
        kw.setdefault('mininterval', LOG_INTERVAL_S)
    return tqdm(*args, **kw)
