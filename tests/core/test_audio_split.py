"""The audio node's stream without JACK: the playback timeline when frames are computed
beside the cycle, and the split loop (frames out, drives back from a controller over a
wire), driven by an ideal controller in this process."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from anc_core import audio
from anc_core.session import SessionConfig

FS, RATE, N = 2000, 48000, 32


def session(K=1, R=1):
    return SessionConfig(fs=FS, K=K, R=R, N=N, paths='', paths_name='jack:test',
                         paths_sha256='0' * 64, mode='realtime', source='tok')


class Echo:
    """An ideal controller on the wire: the drive of frame b is ``gain`` x its reference,
    offered as soon as the frame is sent (``until``: it stops answering after that
    frame; ``token``: its name)."""

    def __init__(self, gain=1.0, until=10 ** 9, token='ctl'):
        self.gain, self.until, self.token = gain, until, token
        self.loop = None
        self.answers: list[str] = []

    def __call__(self, b, x, e):
        if b <= self.until:
            u = np.repeat(self.gain * x[:1], self.loop.K, axis=0)
            self.answers.append(self.loop.offer(b, u, f'tok/{self.token}'))


def run(loop, capture: np.ndarray) -> np.ndarray:
    """The capture (R + K, n) at the device rate through the loop, a cycle at a time
    (the compute thread always in time); the played (K, n)."""
    P = loop.P
    out = []
    for i in range(0, capture.shape[1] - P + 1, P):
        out.append(loop.cycle(capture[:, i:i + P]))
        loop.compute_pending()
    return np.concatenate(out, axis=1)


def split(P, ctl=None, **kw):
    ctl = ctl or Echo()
    loop = audio.SplitLoop(session(), RATE, P, ctl, max_drive=100.0, **kw)
    ctl.loop = loop
    return loop, ctl


def lag_samples(x: np.ndarray, y: np.ndarray) -> float:
    """Where y's cross-correlation with x peaks, in samples (parabolic between)."""
    c = scipy.signal.correlate(y, x, mode='full', method='fft')[len(x) - 1:]
    k = int(np.argmax(c[:len(x) // 2]))
    a, b, d = c[k - 1], c[k], c[k + 1]
    return k + 0.5 * (a - d) / (a - 2 * b + d)


@pytest.mark.parametrize('P', [96, 192, 1024])
def test_a_split_loop_plays_a_reference_where_its_budget_says(P):
    """Band-limited noise in at the reference port, an echoing controller: the speaker
    port plays it back delayed by the loop's stated latency (one period less: here a
    cycle's playback is compared with its own capture; JACK plays it a period later),
    within a sample; that latency is at least what causality needs (the frame, less a
    sample, and the converters) and at most that plus the periods given to the compute
    and the round trip, the period itself and the playback queue."""
    loop, _ = split(P)
    rng = np.random.default_rng(1)
    n = 6 * RATE
    x = scipy.signal.sosfilt(scipy.signal.butter(8, 0.35 * FS, fs=RATE, output='sos'),
                             rng.standard_normal(n))
    cap = np.vstack([x, np.zeros(n)])
    y = run(loop, cap)
    lag = lag_samples(x[:y.shape[1]], y[0]) * FS / RATE + P * FS / RATE
    budget = loop.budget()
    per = P * FS / RATE
    assert budget['round_trip'] >= N - 1e-9 and budget['compute'] >= 8 - 1e-9
    assert lag == pytest.approx(budget['total'], abs=1.0), (lag, budget)
    least = N - 1 + budget['converters'] + budget['compute'] + budget['round_trip']
    assert least - 1.0 <= lag <= least + 1 + per + budget['queue'] + 1.0, (lag, budget)
    assert loop.counts['late_drives'] == 0 and loop.counts['missed_drives'] == 0


def test_each_compute_period_is_one_period_more_latency_and_nothing_else():
    """The same capture through loops that give the computation 1, 2 and 3 periods: the
    playback is the same samples, shifted by exactly one period per period given."""
    P = 192
    rng = np.random.default_rng(2)
    cap = np.vstack([rng.standard_normal(2 * RATE), np.zeros(2 * RATE)])
    outs = []
    for n in (1, 2, 3):
        loop, _ = split(P, compute_s=n * P / RATE)
        assert loop.n_compute == n
        outs.append(run(loop, cap))
    for n in (1, 2):
        np.testing.assert_array_equal(outs[n][:, n * P:], outs[0][:, :-n * P])


def test_when_drives_stop_the_speakers_fade_to_silence_within_one_frame():
    """The controller stops after frame 60: the frame whose drive is missing ramps from
    the last sample played to zero (no step larger than the drive's own), and from one
    frame (plus the converters' ringing) after the last drive on, the speakers are
    silent; the missed drives are counted."""
    P = 192
    loop, ctl = split(P, Echo(until=60))
    n = 3 * RATE
    cap = np.vstack([np.full(n, 0.5), np.zeros(n)])  # a constant drive: 0.5
    y = run(loop, cap)[0]
    loud = np.nonzero(np.abs(y) > 0.45)[0]
    last = loud[-1]  # the last sample of the steady drive
    frame_dev = N * RATE // FS
    tail = int(round(8 * RATE / FS))  # the converters' ringing: a few control samples
    assert np.max(np.abs(y[last + frame_dev + tail:])) < 1e-3
    # no click: the fade steps no more than the steady drive does (the converters'
    # ripple) plus the ramp's own slope
    steady = np.max(np.abs(np.diff(y[last - 4 * frame_dev:last])))
    fade = np.max(np.abs(np.diff(y[last:last + frame_dev + tail])))
    assert fade <= steady + 0.5 / frame_dev, (fade, steady)
    assert loop.counts['missed_drives'] > 0 and loop.counts['late_drives'] == 0


def test_a_second_controller_is_refused_until_the_first_is_gone_then_it_takes_over():
    P = 192
    first = Echo(until=40, token='first')
    loop, _ = split(P, first, release_s=0.5)
    second = Echo(gain=0.25, token='second')
    second.loop = loop

    def both(b, x, e):
        first(b, x, e)
        second(b, x, e)
    loop.send = both
    n = 4 * RATE
    y = run(loop, np.vstack([np.full(n, 1.0), np.zeros(n)]))[0]
    refused = [a for a in second.answers if a]
    assert refused and all('another controller' in a for a in refused[:10])
    assert second.answers[-1] == '' and loop.counts['controllers'] == 2  # it took over
    # played: the first controller's drive (1.0), silence, then the second's (0.25;
    # the converters: 0.1 dB of passband ripple each way, their images 60 dB down)
    assert np.any(np.abs(y - 1.0) < 0.05) and np.allclose(y[-P:], 0.25, rtol=0.05)
    gap = np.abs(y) < 1e-3
    assert gap.sum() >= 0.5 * RATE * 0.9  # silent while the gate waited for release_s


def test_a_drive_that_comes_after_its_frame_played_is_refused_and_counted():
    P = 192
    loop, ctl = split(P, Echo(until=-1))
    run(loop, np.zeros((2, RATE)))
    late = loop.offer(0, np.zeros((1, N)), 'tok/ctl')
    assert 'after it had to play' in late and loop.counts['rejected_drives'] == 1
    assert 'shape' in loop.offer(loop.b, np.zeros((2, N)), 'tok/ctl')
    assert 'NaN' in loop.offer(loop.b, np.full((1, N), np.nan), 'tok/ctl')
    assert 'not from this session' in loop.offer(loop.b, np.zeros((1, N)), 'other/ctl')


def test_a_stalled_controller_in_split_mode_degrades_to_silence_never_to_late_drives():
    """A ControllerRuntime on the wire (as the controller node runs it, at the session's
    io_latency from the audio node's budget) stops answering for 0.5 s, the frames piling
    up. The speakers play silence for the frames it missed (counted by the audio node);
    when it runs again it drops the frames whose drive could no longer play and answers
    from the oldest one that can: of the drives it then sends, at most the budget's
    frames come too late (refused, never played), and from then on every one is in time."""
    import math

    from anc_core import controllers, paths, runtime

    P = 768  # one frame a cycle
    budget = audio.planned_budget(FS, RATE, P, N, split=True)
    s = SessionConfig(fs=FS, K=1, R=1, N=N, paths='', paths_name='jack:test',
                      paths_sha256='0' * 64, mode='realtime', source='tok',
                      io_latency=int(math.ceil(budget['total'])))
    sec = np.zeros((1, 1, 8))
    sec[0, 0, 0] = 1.0
    ps = paths.PathSet(np.zeros((1, 1, 8)), sec, FS, {'name': 'unit'})
    rt = runtime.ControllerRuntime(s, controllers.make('off', controllers.ControllerConfig(),
                                                       ps), output_limit=10.0)
    state = {'stalled': False, 'offers': []}

    def wire(b, x, e):
        rt.reference(b, x, 'tok')
        rt.error(b, e, 'tok')
        if state['stalled']:
            return
        for bb, u in rt.step(b * N / FS):
            state['offers'].append((bb, loop.offer(bb, u + 0.5, 'tok/ctl')))

    loop = audio.SplitLoop(s, RATE, P, wire, max_drive=100.0)
    n = 4 * RATE
    cap = np.vstack([np.zeros(n), np.zeros(n)])
    out = []
    for i in range(0, n - P + 1, P):
        state['stalled'] = 2 * RATE <= i < int(2.5 * RATE)
        out.append(loop.cycle(cap[:, i:i + P]))
        loop.compute_pending()
    y = np.concatenate(out, axis=1)[0]
    L = s.io_latency // N
    late = [b for b, why in state['offers'] if why]
    assert rt.stats['dropped'] > 0
    assert all('after it had to play' in why for _, why in state['offers'] if why)
    assert len(late) <= L, (late, L)
    after = [b for b, why in state['offers'] if b > max(late, default=0)]
    assert after and all(not why for b, why in state['offers'] if b > max(late, default=0))
    assert loop.counts['missed_drives'] >= 0.4 * FS / N  # the stall: silence played
    # silence (after the fade) through the stall's middle, the drive (0.5) before and after
    mid = slice(int(2.2 * RATE), int(2.4 * RATE))
    assert np.max(np.abs(y[mid])) < 1e-3 and np.allclose(y[int(3.5 * RATE):], 0.5,
                                                           atol=0.02)
