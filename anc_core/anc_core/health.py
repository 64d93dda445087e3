"""What a node's diagnostics say of its frame rate and its state, without ROS.

:class:`FrameRate` counts frames over a sliding window, as diagnostic_updater's
``FrequencyStatus`` does, and judges the rate against the session's fs / N: OK within
``tolerance`` of it, WARN outside, ERROR when a session runs and no frame came in the
window. In lockstep the graph runs as fast as it can, so there only the ERROR applies.
:func:`controller_level` is the controller's status level: ERROR while the guard holds it
muted or a build has failed, WARN after guard trips, OK otherwise (deactivated included:
the message names the state).
"""

from __future__ import annotations

import collections

OK, WARN, ERROR, STALE = 'ok', 'warn', 'error', 'stale'


class FrameRate:
    """Frames counted over the last ``window_s`` (frames given with ``tick``)."""

    def __init__(self, window_s: float = 5.0, tolerance: float = 0.1):
        if not window_s > 0 or not 0 < tolerance < 1:
            raise ValueError(f'window_s must be > 0 and tolerance in (0, 1), got '
                             f'{window_s!r}, {tolerance!r}')
        self.window_s, self.tolerance = float(window_s), float(tolerance)
        self.ticks: collections.deque = collections.deque()
        self.total = 0
        self.since: float | None = None  # when counting began (a session)

    def start(self, now: float):
        if self.since is None:
            self.since = now

    def tick(self, now: float, n: int = 1):
        self.start(now)
        self.ticks.append((now, n))
        self.total += n

    def judge(self, now: float, expected_hz: float | None) -> tuple[str, str, dict]:
        """(level, message, values) at ``now``; ``expected_hz`` None: no band (lockstep).
        Before a session (``start``) it is STALE: nothing is expected yet."""
        while self.ticks and self.ticks[0][0] <= now - self.window_s:
            self.ticks.popleft()
        if self.since is None:
            return STALE, 'no session', {'Events since startup': 0}
        span = min(self.window_s, max(now - self.since, 1e-9))
        n = sum(c for _, c in self.ticks)
        hz = n / span
        values = {'Events in window': n, 'Events since startup': self.total,
                  'Duration of window (s)': round(span, 3), 'Actual frequency (Hz)': round(hz, 3)}
        if expected_hz is not None:
            lo, hi = expected_hz * (1 - self.tolerance), expected_hz * (1 + self.tolerance)
            values.update({'Target frequency (Hz)': round(expected_hz, 3),
                           'Minimum acceptable frequency (Hz)': round(lo, 3),
                           'Maximum acceptable frequency (Hz)': round(hi, 3)})
        if n == 0:
            return ERROR, 'no frame in the window', values
        if expected_hz is not None and not lo <= hz <= hi:
            return WARN, f'frequency {hz:.1f} Hz, expected {expected_hz:.1f} Hz', values
        return OK, 'desired frequency met' if expected_hz is not None else \
            f'frequency {hz:.1f} Hz (lockstep: as fast as the graph runs)', values


def controller_level(held: bool, guard_trips: int, failed: bool) -> str:
    """The controller's status level: a guard hold (the drives muted, the weights reset)
    or a failed build is an ERROR, guard trips a WARN."""
    if held or failed:
        return ERROR
    if guard_trips:
        return WARN
    return OK
