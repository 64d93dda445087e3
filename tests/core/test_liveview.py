"""The live view's numbers (anc_core.liveview) without ROS: NR against known gains, spectra
against known tones and Parseval, the EMSE against a known residual, drive levels against
the limit, events, sessions, and messages that are valid JSON of their schemas."""

from __future__ import annotations

import json

import jsonschema
import numpy as np
import pytest

from anc_core import liveview
from anc_core.liveview import CHANNELS, NPERSEG, SCHEMAS, LiveView
from anc_core.session import SessionConfig


def cfg(K=2, fs=2000, N=32, eta_db=-300.0, source='s1') -> SessionConfig:
    return SessionConfig(fs=fs, K=K, R=1, N=N, paths='p', paths_name='p',
                         paths_sha256='0' * 64, eta_db=eta_db, source=source)


def feed(v: LiveView, d: np.ndarray, e: np.ndarray, N: int, start: int = 0,
         order: str = 'de'):
    for b in range(d.shape[1] // N):
        sl = slice(b * N, (b + 1) * N)
        if order == 'de':
            v.disturbance(start + b, d[:, sl])
            v.error(start + b, e[:, sl])
        else:
            v.error(start + b, e[:, sl])
            v.disturbance(start + b, d[:, sl])


@pytest.mark.parametrize('scale', [1e-4, 1.0, 1e3])
def test_running_nr_is_the_attenuation_of_known_gains_at_any_level(scale):
    """e = g_k d per mic: NR = -20 log10 g_k, over the last second and since the start,
    whatever the signals' level; after the gains change, the last second shows the new
    ones alone and the whole session the power-weighted mix."""
    rng = np.random.default_rng(0)
    fs, N = 2000, 25
    v = LiveView()
    v.configure(cfg(fs=fs, N=N))
    d = scale * rng.standard_normal((2, 3 * fs))
    g = np.array([[0.1], [0.5]])
    feed(v, d, g * d, N)
    nr = v.nr()
    assert nr['nr_1s_db'] == pytest.approx([20.0, 6.0206], abs=1e-3)
    assert nr['nr_total_db'] == pytest.approx([20.0, 6.0206], abs=1e-3)
    d2 = scale * rng.standard_normal((2, 2 * fs))
    g2 = np.array([[0.01], [1.0]])
    feed(v, d2, g2 * d2, N, start=3 * fs // N)
    nr = v.nr()
    assert nr['nr_1s_db'] == pytest.approx([40.0, 0.0], abs=1e-3)
    num = (d ** 2).sum(axis=1) + (d2 ** 2).sum(axis=1)
    den = ((g * d) ** 2).sum(axis=1) + ((g2 * d2) ** 2).sum(axis=1)
    assert nr['nr_total_db'] == pytest.approx(list(10 * np.log10(num / den)), abs=1e-3)
    assert nr['t_s'] == pytest.approx(5.0)
    assert [m['label'] for m in nr['mics']] == ['mic 1', 'mic 2']


def test_frames_are_paired_by_index_in_any_order_and_unpaired_ones_do_not_count():
    rng = np.random.default_rng(1)
    N = 32
    d = rng.standard_normal((2, 40 * N))
    e = 0.2 * d * rng.uniform(0.5, 1.5, d.shape)
    a, b = LiveView(), LiveView()
    a.configure(cfg(N=N))
    b.configure(cfg(N=N))
    feed(a, d, e, N, order='de')
    feed(b, d, e, N, order='ed')
    assert a.nr() == b.nr()
    c = LiveView()
    c.configure(cfg(N=N))
    for k in range(40):  # every third disturbance frame lost
        if k % 3:
            c.disturbance(k, d[:, k * N:(k + 1) * N])
        c.error(k, e[:, k * N:(k + 1) * N])
    keep = np.concatenate([np.arange(k * N, (k + 1) * N) for k in range(40) if k % 3])
    want = 10 * np.log10((d[:, keep] ** 2).sum(axis=1) / (e[:, keep] ** 2).sum(axis=1))
    assert c.nr()['nr_total_db'] == pytest.approx(list(want), abs=1e-3)
    assert c.frames_paired == len(keep) // N


def test_the_spectrum_has_its_bins_at_their_frequencies_finds_a_tone_and_keeps_parseval():
    fs, N = 2000, 32
    v = LiveView()
    v.configure(cfg(fs=fs, N=N))
    assert v.spectrum()['freq_hz'] == []  # no samples yet
    rng = np.random.default_rng(2)
    n = 4 * fs
    t = np.arange(n) / fs
    f0 = 187.5  # a bin centre: 24 * fs / 256
    e = np.vstack([np.sin(2 * np.pi * f0 * t), 0.3 * rng.standard_normal(n)])
    feed(v, 2 * e, e, N)
    s = v.spectrum()
    f = np.array(s['freq_hz'])
    assert len(f) == NPERSEG // 2 + 1 and f[0] == 0 and f[-1] == fs / 2
    assert np.allclose(np.diff(f), fs / NPERSEG)
    assert f[np.argmax(s['mics'][0]['error_db'])] == pytest.approx(f0)
    # Parseval on the last 2 s: the PSD integrates to the noise's power
    p = 10 ** (np.array(s['mics'][1]['error_db']) / 10)
    assert np.sum(p) * fs / NPERSEG == pytest.approx(np.var(e[1, -2 * fs:]), rel=0.1)
    pd = 10 ** (np.array(s['mics'][1]['disturbance_db']) / 10)
    assert 10 * np.log10(pd.sum() / p.sum()) == pytest.approx(20 * np.log10(2), abs=0.01)


def test_without_a_disturbance_there_is_no_nr_but_error_power_and_spectrum():
    v = LiveView()
    v.configure(cfg(N=32))
    e = 0.5 * np.random.default_rng(3).standard_normal((2, 4000))
    for k in range(4000 // 32):
        v.error(k, e[:, k * 32:(k + 1) * 32])
    nr = v.nr()
    assert nr['nr_1s_db'] == [None, None] and nr['emse_db'] == [None, None]
    assert nr['error_db'] == pytest.approx(list(10 * np.log10(np.mean(
        e[:, -62 * 32:] ** 2, axis=1))), abs=0.3)
    s = v.spectrum()
    assert len(s['mics']) == 2 and s['mics'][0]['disturbance_db'] is None


def test_emse_is_the_error_power_above_the_announced_background():
    """e = r + eta, eta at eta_db below d's power (as the simulator draws it): the EMSE is
    r's power, within the estimate's spread."""
    rng = np.random.default_rng(4)
    fs, N, n = 2000, 32, 3 * 2000
    d = rng.standard_normal((2, n))
    eta = np.sqrt(10 ** (-30 / 10)) * rng.standard_normal((2, n))
    r = np.array([[0.1], [0.05]]) * rng.standard_normal((2, n))
    v = LiveView()
    v.configure(cfg(fs=fs, N=N, eta_db=-30.0))
    feed(v, d, r + eta, N)
    want = 10 * np.log10(np.mean(r[:, -62 * N:] ** 2, axis=1))
    assert v.nr()['emse_db'] == pytest.approx(list(want), abs=0.5)


def test_drive_levels_are_rms_and_peak_against_the_controllers_output_limit():
    fs, N = 2000, 40
    v = LiveView()
    v.configure(cfg(fs=fs, N=N))
    t = np.arange(2 * fs) / fs
    u = np.vstack([0.5 * np.sin(2 * np.pi * 100 * t), 2.0 * np.sin(2 * np.pi * 50 * t)])
    for b in range(u.shape[1] // N):
        v.drive(b, u[:, b * N:(b + 1) * N])
    m = v.drive_levels()
    assert m['output_limit'] is None and m['rms_db_re_limit'] == [None, None]
    assert m['rms'] == pytest.approx([0.5 / np.sqrt(2), 2 / np.sqrt(2)], rel=1e-3)
    assert m['peak'] == pytest.approx([0.5, 2.0], rel=1e-3)
    v.status('anc_controller', {'output_limit': '4.0', 'algorithm': 'c_fxlms', 'mu': '0.1'})
    m = v.drive_levels()
    assert m['peak_db_re_limit'] == pytest.approx([20 * np.log10(0.5 / 4), 20 * np.log10(0.5)],
                                                  abs=1e-2)


def test_events_are_kept_newest_last_with_their_time_and_counted_by_kind():
    v = LiveView()
    v.configure(cfg(fs=2000, N=32))
    v.event({'event': 'swap', 'frame': '0', 'new': 'c_fxlms'}, 'swap at frame 0')
    for k in range(liveview.EVENTS_KEPT + 5):
        v.event({'event': 'guard_trip', 'frame': str(100 + k), 'reason': 'nan'})
    v.event({'event': 'identified', 'frame': '500', 'rebuild': 'True'})
    v.event({'event': 'hold', 'frame': '501', 'reason': 'x'})
    ev = v.events()
    assert ev['count'] == liveview.EVENTS_KEPT + 8
    assert len(ev['events']) == liveview.EVENTS_KEPT
    assert ev['events'][-1]['kind'] == 'hold' and ev['events'][-1]['t_s'] == 501 * 32 / 2000
    st = v.status_msg()
    assert (st['guard_trips'], st['holds'], st['identified'], st['rebuilds']) == \
        (None, 1, 1, 1)  # the guard's count is the controller's status, not yet in
    assert st['events']['guard_trip'] == liveview.EVENTS_KEPT + 5
    v.status('anc_controller', {'guard_trips': '55', 'algorithm': 'c_fxlms',
                                'state': 'running c_fxlms'})
    v.status('anc_sim', {'deadline_misses': '3', 'frames': '900', 'drive_timeouts': '0'})
    st = v.status_msg()
    assert (st['guard_trips'], st['deadline_misses'], st['sim_frames'], st['state']) == \
        (55, 3, 900, 'running c_fxlms')


def test_a_new_session_starts_afresh_and_the_same_one_again_changes_nothing():
    v = LiveView()
    assert v.configure(cfg(source='a'))
    d = np.ones((2, 32))
    v.disturbance(0, d)
    v.error(0, 0.1 * d)
    assert not v.configure(cfg(source='a'))
    assert v.frames_paired == 1
    assert v.configure(cfg(source='b', K=3))
    assert v.frames_paired == 0 and len(v.nr()['mics']) == 3


def test_every_message_is_json_without_nan_and_valid_for_its_schema():
    v = LiveView()
    for ch in CHANNELS:  # before any session
        jsonschema.validate(json.loads(json.dumps(v.message(ch), allow_nan=False)),
                            SCHEMAS[ch][1])
    v.configure(cfg(fs=2000, N=32, eta_db=-40))
    d = np.random.default_rng(5).standard_normal((2, 3000))
    e = d.copy()
    e[1] = 0.0  # a silent mic: NR +inf, error power -inf: both None on the wire
    feed(v, d[:, :2976], e[:, :2976], 32)
    v.drive(0, np.zeros((2, 32)))
    v.status('anc_controller', {'output_limit': 'None'})
    v.event({'event': 'swap', 'frame': '3'})
    for ch in CHANNELS:
        m = json.loads(json.dumps(v.message(ch), allow_nan=False))
        jsonschema.validate(m, SCHEMAS[ch][1])
    assert v.nr()['nr_1s_db'][1] is None
    assert len({name for name, _ in SCHEMAS.values()}) == len(CHANNELS) == len(SCHEMAS)


def test_an_audio_node_that_runs_the_controller_gives_its_status_and_limit():
    v = LiveView()
    v.configure(cfg(N=32))
    v.status('anc_audio', {'algorithm': 'dc_fxlms', 'mu': '0.05', 'output_limit': '2.0',
                           'xruns': '4', 'late_drives': '2', 'frames': '100'})
    v.drive(0, np.ones((2, 32)))
    st = v.status_msg()
    assert (st['algorithm'], st['xruns'], st['deadline_misses'], st['sim_frames']) == \
        ('dc_fxlms', 4, 2, 100)
    assert v.drive_levels()['peak_db_re_limit'] == pytest.approx([-6.0206] * 2, abs=1e-3)


def test_a_frame_fed_twice_counts_once():
    v = LiveView()
    v.configure(cfg(N=32))
    d = np.random.default_rng(6).standard_normal((2, 10 * 32))
    feed(v, d, 0.1 * d, 32)
    once = v.nr()
    feed(v, d[:, :5 * 32], 0.5 * d[:, :5 * 32], 32, start=5)  # frames 5..9 again
    assert v.nr() == once and v.frames_paired == 10


@pytest.mark.parametrize('M', [1, 7, 16, 80, 400])
def test_blocks_of_frames_give_the_numbers_of_frame_by_frame_feeding(M):
    """The monitor stream's blocks (any length, also longer than the NR window, the
    spectrum's window and the frames kept waiting for a mate, and one that overlaps frames
    fed before) give the numbers that feeding frame by frame gives."""
    rng = np.random.default_rng(7)
    N, n = 32, 600
    d = rng.standard_normal((2, n * N))
    e = 0.3 * d + 0.01 * rng.standard_normal(d.shape)
    u = rng.standard_normal(d.shape)
    a, b = LiveView(), LiveView()
    a.configure(cfg(N=N))
    b.configure(cfg(N=N))
    for k in range(n):
        sl = slice(k * N, (k + 1) * N)
        a.disturbance(k, d[:, sl])
        a.error(k, e[:, sl])
        a.drive(k, u[:, sl])
    for k0 in range(0, n, M):
        sl = slice(k0 * N, min(k0 + M, n) * N)
        b.block(k0, e[:, sl], d[:, sl], u[:, sl])
    b.block(n - 3, e[:, -3 * N:], d[:, -3 * N:], u[:, -3 * N:])  # seen already
    for m in ('nr', 'spectrum', 'drive_levels'):
        x, y = getattr(a, m)(), getattr(b, m)()
        assert json.dumps(x) == json.dumps(y), m
