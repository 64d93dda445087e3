"""anc_core.audio: the converters, the playback queue, the audio node's cycle and the
JACK plant, closed in one process (the JACK clients run the same objects)."""

from __future__ import annotations

import numpy as np
import pytest

from anc_bringup import graphparams
from anc_core import audio, host, paths
from anc_core.session import SessionConfig


def tone(f: float, fs: int, n: int) -> np.ndarray:
    return np.sin(2 * np.pi * f * np.arange(n) / fs)[None]


@pytest.mark.parametrize('quality', ['low_latency', 'LQ'])
def test_a_tone_goes_up_to_the_device_rate_and_back_unchanged(quality):
    fs, rate, n = 2000, 48000, 4000
    up, down = audio.Bridge(fs, rate, 1, quality), audio.Bridge(rate, fs, 1, quality)
    x = tone(300.0, fs, n)
    y = np.concatenate([down(up(x[:, i:i + 10])) for i in range(0, n, 10)], axis=1)
    hi = up(np.zeros((1, 0)))
    assert hi.shape == (1, 0)
    tail = y[0, -1000:]
    gain_db = 20 * np.log10(np.sqrt(2) * np.std(tail))
    assert abs(gain_db) < 0.5, gain_db  # the pass band: flat
    lag = audio.measure_delay(fs, rate, quality) - (n - y.shape[1])  # less what is held
    # the tone came back late by the measured round trip, to within a sample (a tone tells
    # the lag modulo its period, 6.7 samples: the lags tried are those of one period)
    m, k = y.shape[1], int(lag) - int(lag) % 7
    err = {d: np.max(np.abs(tail - x[0, m - 1000 - d:m - d])) for d in range(k, k + 7)}
    best = min(err, key=err.get)
    assert abs(best - lag) <= 1.0 and err[best] < 0.3, (best, lag, err[best])


def test_the_low_latency_converters_are_the_fast_ones():
    fast = audio.measure_delay(2000, 48000, 'low_latency')
    slow = audio.measure_delay(2000, 48000, 'LQ')
    assert 0 <= fast < 6 and slow > 10 * fast, (fast, slow)  # control samples


@pytest.mark.parametrize('rate', [48000, 96000, 44100])
def test_the_low_latency_converters_keep_aliases_out_of_the_band_within_4_samples(rate):
    """Both directions together add at most 4 control samples where the device rate is a
    whole multiple of fs (the band limit alone), 6 through soxr's cubic stream otherwise;
    no tone above (1 - BAND) fs comes down into [0, BAND fs] less than the band limit's
    stop-band attenuation below it, and a tone in the band goes up with each of its
    images at least that far down (all of them together: 10 log10 of their count more)."""
    delay = audio.measure_delay(2000, rate, 'low_latency')
    assert 0 < delay <= (4.0 if rate % 2000 == 0 else 6.0), delay
    a = audio.aliasing_db(2000, rate)
    stop = -audio.BAND_STOP_DB
    assert a['down'] <= stop + 0.5, a
    images = (rate // 2) / 2000  # about this many images below the device's Nyquist
    assert a['up'] <= stop + 10 * np.log10(2 * images) + 0.5, a


def test_a_converter_refuses_a_block_of_the_wrong_shape_and_bad_settings():
    b = audio.Bridge(48000, 2000, 3)
    with pytest.raises(audio.AudioError, match=r'\(2, 5\); expected \(3, n\)'):
        b(np.zeros((2, 5)))
    with pytest.raises(audio.AudioError, match='quality must be one of'):
        audio.Bridge(48000, 2000, 1, 'best')
    with pytest.raises(audio.AudioError, match='must be positive'):
        audio.Bridge(0, 2000, 1)


@pytest.mark.parametrize('P, frame_dev', [(256, 768), (1024, 768), (64, 768), (100, 441.0),
                                          (512, 705.6)])
def test_the_playback_prefill_is_the_least_queue_that_never_runs_dry(P, frame_dev):
    """Simulated on the capture's grid: with the prefill no cycle plays short; with one
    sample less some cycle does (unless none is needed)."""
    need = audio.playback_prefill(P, frame_dev, margin=0)

    def short_cycles(prefill):
        have, done, short = float(prefill), 0, 0
        for c in range(1, 5000):
            frames = int((c * P) // frame_dev)
            have += (frames - done) * frame_dev
            done = frames
            if done:
                have -= P
                short += have < -1e-9
                have = max(have, 0.0) if have < -1e-9 else have
        return short

    assert short_cycles(need) == 0
    if need:
        assert short_cycles(need - 1) > 0


def controller(ps, N, taps=0, **kw):
    p = {**{k: v[0] for k, v in graphparams.CONTROLLER.items()},
         'secondary_model': 'identify', 'identify_seconds': 3.0, **kw}
    h = host.ControllerHost(p)
    h.identify_taps = taps
    h.start(SessionConfig.for_paths(ps, N, source='jack', mode='realtime'))
    return h


def closed_loop(ps, seconds, P=256, N=32, rate=48000, change='', **kw):
    """The cabin and the audio node's loop on one stream, a period apart (JACK's graph
    breaks the feedback loop by a period)."""
    cab = audio.JackPlant(ps, rate, P, 'tonal', seed=1, secondary_change=change)
    plan = audio.planned_budget(ps.fs, rate, P, N)
    h = controller(ps, N, audio.identify_taps(plan['total'] + cab.latency(), ps.fs), **kw)
    loop = audio.AudioLoop(h, rate, P)
    audio.run_closed(cab, loop, seconds)
    return cab, h, loop


@pytest.mark.parametrize('P', [256, 1024])
def test_the_loop_identifies_its_paths_through_the_chain_and_reduces_a_tone(freefield, P):
    """The controller measures its secondary paths through the converters, the frame and
    the periods: their onset is the true one plus the loop's latency, as budgeted; c_fxlms
    on that model then reduces the cabin's tonal noise (NR from the cabin's truth). At a
    period of 1024 the latency (about 70 samples) is longer than the default identified
    length (64 taps): the loop asks for room for it."""
    cab, h, loop = closed_loop(freefield, 12.0, P=P, algorithm='c_fxlms')
    assert h.mode == 'identify' and h.ps is not None and h.rt.ctrl.name == 'c_fxlms'
    extra = paths.onset(h.ps.secondary) - paths.onset(freefield.secondary)
    budget = loop.budget()
    # causal: never sooner than a frame; never later than the budget and the cabin's own
    # converters (the onset, at -20 dB of a path's peak, comes a few samples early)
    assert np.all(extra >= budget['frame']), (extra, budget)
    assert np.all(extra <= budget['total'] + cab.latency()), (extra, budget)
    assert loop.counts['late_drives'] == 0 and loop.counts['frames'] > 0 and cab.short == 0
    nr = cab.nr_db()
    assert np.all(nr > 10), nr


def test_the_cycle_refuses_a_capture_of_the_wrong_shape(freefield):
    h = controller(freefield, 32, algorithm='off')
    loop = audio.AudioLoop(h, 48000, 256)
    with pytest.raises(audio.AudioError, match=r'capture block of shape \(3, 100\)'):
        loop.cycle(np.zeros((3, 100)))
    assert loop.cycle(np.zeros((3, 256))).shape == (2, 256)  # and it goes on
    with pytest.raises(audio.AudioError, match='at least the control rate'):
        audio.AudioLoop(h, 1000, 256)
    h.close()


def test_a_stalled_telemetry_consumer_loses_the_oldest_frames_counted_and_no_memory(freefield):
    """The ring holds its size whatever the consumer does; the drain hands out the newest
    frames in order and counts the ones it lost; a consumer that keeps up loses none."""
    h = controller(freefield, 32, algorithm='off')
    loop = audio.AudioLoop(h, 48000, 256, telemetry=16)
    cap = np.zeros((3, 256))
    for _ in range(300):  # 100 frames, nobody draining
        loop.cycle(cap)
        loop.compute_pending()
    assert len(loop.telemetry) == 16
    frames, dropped = loop.drain()
    assert [f[0] for f in frames] == list(range(84, 100)) and dropped == 84
    for _ in range(30):  # 10 frames, drained every cycle
        loop.cycle(cap)
        loop.compute_pending()
        loop.drain()
    assert loop.dropped == 84 and loop._drained == 109
    h.close()


def test_the_audio_bench_passes_the_controllers_whole_table():
    from anc_core.bench import audio as bench_audio

    table = graphparams.AUDIO
    assert set(bench_audio.CONTROLLER) <= set(table)
    assert {k: v for k, v in bench_audio.CONTROLLER.items() if k != 'identify_seconds'} == \
        {k: table[k][0] for k in bench_audio.CONTROLLER if k != 'identify_seconds'}
    assert set(graphparams.CONTROLLER) == set(bench_audio.CONTROLLER)


def test_the_cabin_applies_a_secondary_change_and_the_loop_follows_it(freefield):
    """A seat moved at 8 s (the secondary paths 6 dB louder): the cabin switches its plant
    there, the controller detects the change through the chain, re-identifies, and the
    tone is reduced again by the end."""
    cab, h, loop = closed_loop(freefield, 20.0, change='gain:6@8', algorithm='c_fxlms')
    kinds = [ev.kind for ev in h.rt.events]
    assert cab.changed and 'change_detected' in kinds, kinds
    assert kinds.count('identified') >= 2, kinds  # start-up, then after the change
    d, e = cab.recorded()
    tail = slice(d.shape[1] - 2 * freefield.fs, d.shape[1])  # the last 2 s
    nr = 10 * np.log10(np.mean(d[:, tail] ** 2, axis=1) / np.mean(e[:, tail] ** 2, axis=1))
    assert np.all(nr > 10), nr


def test_the_cabin_reports_nr_over_the_span_its_loudspeakers_played(freefield):
    # An ideal drive (-d through the inverse of a pure-delay plant is not causal; here the
    # drive is an exact anti-noise of a tone fed for 2 s, then the drives stop): the
    # resampler's decay after the stop is not playing, so the NR window ends with the
    # drives and the NR equals that over the window's own samples
    rate, P = 48000, 1024
    cab = audio.JackPlant(freefield, rate, P, 'tonal', seed=1)
    rng = np.random.default_rng(3)
    for i in range(int(3.0 * rate / P)):
        spk = 0.1 * rng.standard_normal((freefield.K, P)) if i < int(2.0 * rate / P) \
            else np.zeros((freefield.K, P))
        cab.cycle(spk)
    a, b = cab.nr_window()
    d, e = cab.recorded()
    stop = int(2.0 * rate / P) * P * freefield.fs // rate
    assert b <= stop + 192 < d.shape[1] - 1000, (b, stop)  # not the silence after it
    want = 10 * np.log10(np.mean(d[:, a:b] ** 2, axis=1) / np.mean(e[:, a:b] ** 2, axis=1))
    np.testing.assert_allclose(cab.nr_db(), want)
