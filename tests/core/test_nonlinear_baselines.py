"""The nonlinear-ANC baselines (thf_fxlms, flann_fxlms, vfxlms): each against its plain numpy
per-sample loop (frames 1 and 32, linear and saturating loudspeakers), the fused loop equal
to the frame loop bit for bit, THF without a curve equal to c_fxlms, THF on a tanh plant,
their defaults converging on a saturating plant, bad configuration values refused."""

import numpy as np
import pytest

from anc_core import controllers, engine, metrics, plant, reference
from anc_core.controllers import ControllerConfig, ControllerError
from anc_core.controllers.nonlinear import tanh_model

BASELINES = ['thf_fxlms', 'flann_fxlms', 'vfxlms']


@pytest.fixture(scope='module')
def sig_room(room):
    return plant.make_signals(room, 'white', 3000, seed=11)


def _numpy_loop(alg, ctrl, room, sig, L, curve, frame):
    kw = dict(loudspeaker=curve, frame=frame, normalized=True, eps=ctrl.cfg.eps)
    args = (room.primary, room.secondary, room.secondary, sig.x, sig.eta, L, ctrl.mu)
    if alg == 'thf_fxlms':
        return reference.thf_fxlms_numpy(*args, beta=ctrl.beta, **kw)
    if alg == 'flann_fxlms':
        return reference.flann_fxlms_numpy(*args, order=ctrl.P, s=ctrl.s, **kw)
    return reference.vfxlms_numpy(*args, M=ctrl.M, s=1.0 / ctrl.inv_s, **kw)


@pytest.mark.parametrize('alg', BASELINES)
@pytest.mark.parametrize('frame', [1, 32])
@pytest.mark.parametrize('spec', ['', 'sef:1'])
def test_matches_numpy_loop(room, sig_room, alg, frame, spec):
    # whiten 0: the numpy loops do not whiten (the whitening is c_fxlms's, tested there)
    cfg = ControllerConfig(L=64, mu=0.05, normalized=True, leakage=0.0, whiten=0,
                           flann_order=2, volterra_memory=6)
    curve = engine.resolve_loudspeaker(spec, room, sig_room.x)
    res = engine.run(room, alg, sig_room, cfg, frame_size=frame, loudspeaker=curve)
    ctrl = engine.make_controller(alg, room, cfg, sig_room.x, loudspeaker=curve)
    if alg == 'thf_fxlms':
        assert (ctrl.beta > 0) == (not curve.linear)
    e, u = _numpy_loop(alg, ctrl, room, sig_room, 64, None if curve.linear else curve, frame)
    # the loop adapts: its error is not the disturbance
    assert np.mean(e[:, -1000:] ** 2) < 0.8 * np.mean(res.d[:, -1000:] ** 2)
    assert np.max(np.abs(res.e - e)) < 1e-9 * np.max(np.abs(e))
    assert np.max(np.abs(res.u - u)) < 1e-9 * np.max(np.abs(u))


@pytest.mark.parametrize('alg', BASELINES)
@pytest.mark.parametrize('frame', [1, 7, 32])
def test_fused_equals_frame_loop(room, sig_room, alg, frame):
    for spec in ('', 'sef:2'):
        fused = engine.run(room, alg, sig_room, frame_size=frame, loudspeaker=spec,
                           fused=True)
        loop = engine.run(room, alg, sig_room, frame_size=frame, loudspeaker=spec,
                          fused=False)
        np.testing.assert_array_equal(fused.e, loop.e)
        np.testing.assert_array_equal(fused.u, loop.u)


def test_state_round_trip_continues_the_same(room, sig_room):
    n = sig_room.x.shape[1] // 2
    for alg in BASELINES:
        a = engine.make_controller(alg, room, None, sig_room.x)
        b = engine.make_controller(alg, room, None, sig_room.x)
        pl = plant.Plant(room)
        for i in range(0, n, 32):
            u = a.drive(sig_room.x[:, i:i + 32])
            a.adapt(pl.error(u, sig_room.d[:, i:i + 32]))
        b.load_state(a.state())
        x = sig_room.x[:, n:n + 32]
        np.testing.assert_array_equal(a.drive(x), b.drive(x))


def test_thf_without_a_curve_is_c_fxlms(room, sig_room):
    for spec in ('', 'sef:inf'):
        thf = engine.run(room, 'thf_fxlms', sig_room, frame_size=1, loudspeaker=spec)
        cfx = engine.run(room, 'c_fxlms', sig_room, frame_size=1, loudspeaker=spec)
        np.testing.assert_array_equal(thf.e, cfx.e)
    # a saturating plant the controller does not know (identified model): linear THF
    thf = engine.run(room, 'thf_fxlms', sig_room, loudspeaker='sef:1',
                     known_loudspeaker=False)
    cfx = engine.run(room, 'c_fxlms', sig_room, loudspeaker='sef:1', known_loudspeaker=False)
    np.testing.assert_array_equal(thf.e, cfx.e)


def test_tanh_model_exact_for_tanh_and_close_for_sef(room, sig_room):
    curve = engine.resolve_loudspeaker('tanh:2,0.5', room, sig_room.x)
    alpha, beta = tanh_model(curve)
    u = np.linspace(-3, 3, 301) * curve.knee
    np.testing.assert_allclose(alpha * np.tanh(beta * u), curve.apply(u), rtol=1e-12)
    sef = engine.resolve_loudspeaker('sef:1', room, sig_room.x)
    alpha, beta = tanh_model(sef)
    u = np.linspace(-3, 3, 301) * sef.knee
    err = alpha * np.tanh(beta * u) - sef.apply(u)
    assert np.sqrt(np.mean(err ** 2)) < 0.05 * np.sqrt(np.mean(sef.apply(u) ** 2))
    assert tanh_model(None) == (np.inf, 0.0)


def _tail_nr(res):
    n = res.e.shape[1]
    tail = slice(n - n // 4, None)
    return float(np.mean(metrics.nr_db(res.d[:, tail], res.e[:, tail])))


def test_thf_on_a_tanh_plant(room):
    sig = plant.make_signals(room, 'white', 2000 * 20, seed=5)
    linear = _tail_nr(engine.run(room, 'c_fxlms', sig))
    # mild saturation (the drive's peaks reach the knee): THF with the plant's own
    # alpha, beta ends within 1 dB of c_fxlms on the linear plant
    mild = _tail_nr(engine.run(room, 'thf_fxlms', sig, loudspeaker='tanh:8,0.125'))
    assert mild > linear - 1.0, (mild, linear)
    # strong saturation: the slope gain holds the drive back where the loudspeaker cannot
    # follow, and THF ends no worse than c_fxlms there
    thf = engine.run(room, 'thf_fxlms', sig, loudspeaker='tanh:1,1')
    cfx = engine.run(room, 'c_fxlms', sig, loudspeaker='tanh:1,1')
    assert np.sqrt(np.mean(thf.u ** 2)) < 0.8 * np.sqrt(np.mean(cfx.u ** 2))
    assert _tail_nr(thf) > _tail_nr(cfx) - 0.3


@pytest.mark.parametrize('noise', ['white', 'car'])
def test_defaults_converge_on_a_saturating_plant(room, noise):
    sig = plant.make_signals(room, noise, 2000 * 12, seed=2)
    off = _tail_nr(engine.run(room, 'off', sig, loudspeaker='sef:2'))
    for alg in BASELINES:
        nr = {}
        for gain in (1.0, 30.0):  # scale-free: the same at a 30x louder reference
            s = plant.Signals(sig.x * gain, sig.d * gain, sig.eta * gain)
            nr[gain] = _tail_nr(engine.run(room, alg, s, loudspeaker='sef:2'))
        assert nr[1.0] > off + 5.0, (alg, noise, nr)
        assert abs(nr[30.0] - nr[1.0]) < 0.5, (alg, noise, nr)


def test_cost_is_stated(room, sig_room):
    for alg in BASELINES:
        c = engine.make_controller(alg, room, None, sig_room.x)
        base = engine.make_controller('c_fxlms', room, None, sig_room.x).macs_per_sample()
        assert c.macs_per_sample() > base
    v = engine.make_controller('vfxlms', room, ControllerConfig(volterra_memory=4), sig_room.x)
    assert v.macs_per_sample() < engine.make_controller('vfxlms', room, None,
                                                         sig_room.x).macs_per_sample()


@pytest.mark.parametrize('bad', [dict(flann_order=0), dict(flann_order=9),
                                 dict(flann_order=1.5), dict(volterra_memory=0),
                                 dict(volterra_memory=65), dict(volterra_memory=True)])
def test_bad_values_refused(bad):
    with pytest.raises(ControllerError, match=next(iter(bad))):
        ControllerConfig(**bad)


def test_registered():
    assert set(BASELINES) <= set(controllers.available())
