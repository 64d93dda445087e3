"""anc_core.health: the frame rate as a frequency status and the controller's level."""

from __future__ import annotations

import pytest

from anc_core import health


def _rate(hz: float, seconds: float, t0: float = 100.0) -> health.FrameRate:
    r = health.FrameRate(window_s=5.0, tolerance=0.1)
    r.start(t0)
    for i in range(int(seconds)):  # one report a second, as the nodes tick it
        r.tick(t0 + i + 1, int(round(hz)))
    return r


def test_a_rate_within_ten_percent_of_fs_over_n_is_ok_outside_warn_none_error():
    fs_n = 2000 / 32
    assert _rate(fs_n, 10).judge(110.0, fs_n)[0] == health.OK
    assert _rate(fs_n * 1.05, 10).judge(110.0, fs_n)[0] == health.OK
    level, msg, values = _rate(fs_n * 0.8, 10).judge(110.0, fs_n)
    assert level == health.WARN and 'expected 62.5 Hz' in msg
    assert values['Minimum acceptable frequency (Hz)'] == pytest.approx(56.25)
    assert values['Actual frequency (Hz)'] == pytest.approx(50.0)
    # frames stopped: after the window has passed, no frame in it
    assert _rate(fs_n, 10).judge(116.0, fs_n)[0] == health.ERROR
    # lockstep (no band): any rate is OK, none still an ERROR
    assert _rate(fs_n * 15, 10).judge(110.0, None)[0] == health.OK
    assert _rate(fs_n * 15, 10).judge(120.0, None)[0] == health.ERROR
    # before a session nothing is expected
    assert health.FrameRate().judge(0.0, fs_n)[0] == health.STALE


def test_a_young_session_is_judged_over_the_time_it_has_run():
    r = _rate(62.5, 2)  # two seconds in: 125 frames over 2 s, not over the 5-s window
    assert r.judge(102.0, 62.5)[0] == health.OK


def test_the_controllers_level_says_hold_and_failure_are_errors():
    assert health.controller_level(False, 0, False) == health.OK
    assert health.controller_level(False, 3, False) == health.WARN
    assert health.controller_level(True, 3, False) == health.ERROR
    assert health.controller_level(False, 0, True) == health.ERROR
    with pytest.raises(ValueError, match='tolerance'):
        health.FrameRate(tolerance=1.5)
