"""The FxLMS controllers' reference whitening: learned from the reference's first second,
the same in the fused engine and frame by frame, a white reference left bit for bit, the
drive without a step at the switch, carried by the controller's state, and the K = 8
cabin on car noise brought within 3 dB of the Wiener bound where plain FxLMS is not."""

import copy

import numpy as np
import pytest

from anc_core import controllers, engine, metrics, pathsets, plant
from anc_core.controllers import ControllerConfig, ControllerError
from anc_core.controllers.fxlms import WHITEN_MIN_DB, WHITEN_S, whitening_filter


@pytest.fixture(scope='module')
def car_room(room):
    return plant.make_signals(room, 'car', 6000, seed=3)


def test_the_whitening_filter_predicts_a_colored_reference_and_not_a_white_one():
    """An AR(2) reference is predicted by its gain (to within the floor's cost); white
    noise by about nothing; the filter's gain holds at any level."""
    rng = np.random.default_rng(1)
    w = rng.standard_normal((1, 40000))
    from scipy import signal
    ar = signal.lfilter([1.0], [1.0, -1.6, 0.8], w)
    true_gain = 10 * np.log10(np.var(ar) / np.var(w))
    for scale in (1e-3, 1.0, 1e3):
        A, g = whitening_filter(scale * ar, 8)
        assert A[0, 0] == 1.0
        assert true_gain - 3 < g[0] <= true_gain + 0.1, (g, true_gain)
    A, g = whitening_filter(w, 8)
    assert abs(g[0]) < 0.1 and np.max(np.abs(A[0, 1:])) < 0.05
    A, g = whitening_filter(np.zeros((1, 100)), 8)
    assert g[0] == 0 and np.all(A[0] == np.r_[1.0, np.zeros(8)])


@pytest.mark.parametrize('algorithm', ['dc_fxlms', 'c_fxlms'])
@pytest.mark.parametrize('frame', [1, 32, 48])
def test_whitening_fused_equals_frame_loop_exactly(room, car_room, algorithm, frame):
    """On car noise the whitening switches on; the fused engine and the frame-by-frame
    drive/adapt calls decide it at the same frame and give the same bits (48 does not
    divide the 2000 samples watched)."""
    cfg = ControllerConfig()
    fused = engine.run(room, algorithm, car_room, cfg, frame_size=frame, fused=True)
    loop = engine.run(room, algorithm, car_room, cfg, frame_size=frame, fused=False)
    np.testing.assert_array_equal(fused.e, loop.e)
    np.testing.assert_array_equal(fused.u, loop.u)


def _frames(ctrl, p, sig, a, b, N):
    out = []
    for i in range(a, b, N):
        u = ctrl.drive(sig.x[:, i:i + N])
        ctrl.adapt(p.error(u, sig.d[:, i:i + N], sig.eta[:, i:i + N]))
        out.append(u)
    return np.hstack(out)


def test_a_white_reference_is_left_as_it_is_and_a_colored_one_whitened(room, car_room):
    white = plant.make_signals(room, 'white', 6000, seed=3)
    for sig, whitens in ((white, False), (car_room, True)):
        ctrl = controllers.make('c_fxlms', ControllerConfig(), room)
        _frames(ctrl, plant.Plant(room), sig, 0, 4000, 32)
        assert (ctrl.wh_fir is not None) == whitens
        assert (np.max(ctrl.whiten_gain_db) >= WHITEN_MIN_DB) == whitens
    a = engine.run(room, 'c_fxlms', white, ControllerConfig(), frame_size=32)
    b = engine.run(room, 'c_fxlms', white, ControllerConfig(whiten=0), frame_size=32)
    np.testing.assert_array_equal(a.e, b.e)


def test_the_drive_goes_on_without_a_step_where_the_whitening_starts(room, car_room):
    """Up to the deciding frame the drive is the unwhitened controller's, bit for bit; in
    the frame after it, the weights taken over as W * A^-1 play nearly the same drive."""
    N = 32
    n_w = int(np.ceil(WHITEN_S * room.fs / N)) * N
    runs = {}
    for wh in (None, 0):
        ctrl = controllers.make('c_fxlms', ControllerConfig(whiten=wh), room)
        runs[wh] = _frames(ctrl, plant.Plant(room), car_room, 0, n_w + N, N)
    np.testing.assert_array_equal(runs[None][:, :n_w], runs[0][:, :n_w])
    last = slice(n_w, n_w + N)
    err = np.sqrt(np.mean((runs[None][:, last] - runs[0][:, last]) ** 2))
    assert err < 0.05 * np.sqrt(np.mean(runs[0][:, last] ** 2)), err


@pytest.mark.parametrize('at', [800, 3200])
def test_the_state_carries_the_whitening_watching_and_decided(room, car_room, at):
    """A controller loaded with another's state mid-way (still watching at 800 samples,
    whitening at 3200) goes on exactly as the original."""
    N = 32
    a = controllers.make('dc_fxlms', ControllerConfig(), room)
    pa = plant.Plant(room)
    _frames(a, pa, car_room, 0, at, N)
    b = controllers.make('dc_fxlms', ControllerConfig(), room)
    b.load_state(a.state())
    pb = copy.deepcopy(pa)
    ua = _frames(a, pa, car_room, at, 6000, N)
    ub = _frames(b, pb, car_room, at, 6000, N)
    np.testing.assert_array_equal(ua, ub)
    assert b.wh_fir is not None
    if at > WHITEN_S * room.fs:  # a whitening of another order does not fit
        other = controllers.make('dc_fxlms', ControllerConfig(whiten=4), room)
        with pytest.raises(ControllerError, match='order'):
            other.load_state(a.state())


@pytest.mark.parametrize('bad', [-1, 65, 2.5, True])
def test_a_bad_whitening_order_is_refused(bad):
    with pytest.raises(ControllerError, match='whiten'):
        ControllerConfig(whiten=bad)


def test_the_cabin_on_car_noise_comes_within_3_db_of_the_wiener_bound():
    """cabin8 (K = 8), car noise, c_fxlms at its defaults: over 140-160 s every seat's
    EMSE is within 3 dB of the Wiener bound's; without the whitening it is not (9.0 dB
    there, 4.0-4.4 dB after 600 s)."""
    ps = pathsets.resolve('cabin8')
    sig = plant.make_signals(ps, 'car', int(160 * ps.fs), 0)
    tail = slice(140 * ps.fs, None)

    def emse(alg, cfg):
        with np.errstate(all='ignore'):
            res = engine.run(ps, alg, sig, cfg, frame_size=32)
        return np.mean((res.e[:, tail] - res.eta[:, tail]) ** 2, axis=1)

    w = emse('wiener', ControllerConfig())
    seats = ps.meta['seats']

    def worst_seat_gap(v):
        gap = []
        for s in dict.fromkeys(seats):
            ks = [k for k in range(ps.K) if seats[k] == s]
            gap.append(metrics.db(np.mean(v[ks])) - metrics.db(np.mean(w[ks])))
        return max(gap)
    assert worst_seat_gap(emse('c_fxlms', ControllerConfig())) < 3.0
    assert worst_seat_gap(emse('c_fxlms', ControllerConfig(whiten=0))) > 3.0


def test_drive_weights_are_what_plays_from_the_reference_itself(room, car_room):
    """Once whitening, the drive is W' * (A * x): drive_weights() (W' * A) applied to the
    raw reference gives the same drive (what a hand-over to a decoupled controller maps)."""
    N, at = 32, 3200
    ctrl = controllers.make('c_fxlms', ControllerConfig(), room)
    p = plant.Plant(room)
    _frames(ctrl, p, car_room, 0, at, N)
    Wd = ctrl.drive_weights()
    assert ctrl.wh_fir is not None and Wd.shape == (room.K, 1, 160 + 8)
    u = ctrl.drive(car_room.x[:, at:at + N])
    n = Wd.shape[2]
    x = car_room.x[0, at - n + 1:at + N]
    want = np.stack([np.convolve(x, Wd[k, 0], mode='valid') for k in range(room.K)])
    np.testing.assert_allclose(u, want, rtol=1e-9, atol=1e-12 * np.abs(want).max())


def test_a_reference_silent_at_first_is_watched_until_it_sounds(room, car_room):
    """Two seconds of silence, then car noise: the whitening is decided on the noise (a
    silent second says nothing of the spectrum), the same in the fused engine and frame
    by frame."""
    n0 = 2 * room.fs
    x = np.concatenate([np.zeros((1, n0)), car_room.x[:, :4000]], axis=1)
    d = np.concatenate([np.zeros((room.K, n0)), car_room.d[:, :4000]], axis=1)
    eta = np.concatenate([car_room.eta[:, :n0], car_room.eta[:, :4000]], axis=1)
    sig = plant.Signals(x, d, eta)
    ctrl = controllers.make('c_fxlms', ControllerConfig(), room)
    _frames(ctrl, plant.Plant(room), sig, 0, x.shape[1] - 32, 32)
    assert ctrl.wh_fir is not None
    fused = engine.run(room, 'c_fxlms', sig, ControllerConfig(), frame_size=32, fused=True)
    loop = engine.run(room, 'c_fxlms', sig, ControllerConfig(), frame_size=32, fused=False)
    np.testing.assert_array_equal(fused.e, loop.e)
