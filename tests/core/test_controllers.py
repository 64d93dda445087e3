import numpy as np
import pytest

from anc_core import controllers, engine, metrics, plant, reference
from anc_core.controllers import ControllerConfig, ControllerError
from anc_core.plant import FrameError

LINEAR = ['off', 'dc_fxlms', 'c_fxlms', 'wiener']


@pytest.fixture(scope='module')
def sig_room(room):
    return plant.make_signals(room, 'white', 6000, seed=11)


@pytest.mark.parametrize('algorithm', LINEAR)
@pytest.mark.parametrize('frame', [1, 7, 32])
@pytest.mark.parametrize('variant', [dict(), dict(normalized=True, mu=0.05, leakage=1e-3)])
def test_fused_engine_equals_frame_loop_exactly(room, sig_room, algorithm, frame, variant):
    cfg = ControllerConfig(L=64, **variant)
    fused = engine.run(room, algorithm, sig_room, cfg, frame_size=frame, fused=True)
    loop = engine.run(room, algorithm, sig_room, cfg, frame_size=frame, fused=False)
    np.testing.assert_array_equal(fused.e, loop.e)
    np.testing.assert_array_equal(fused.u, loop.u)


@pytest.mark.parametrize('algorithm', ['c_fxlms', 'dc_fxlms'])
@pytest.mark.parametrize('frame', [1, 32])
@pytest.mark.parametrize('leakage', [0.0, 0.05])
def test_matches_textbook_numpy_loop(room, sig_room, algorithm, frame, leakage):
    # leakage 0.05 at mu 2e-3: the weights shrink by 1e-4 per sample, which moves the
    # error by far more than the 1e-9 tolerance over 3000 samples
    mu = 2e-3
    n = 3000
    sig = plant.Signals(sig_room.x[:, :n], sig_room.d[:, :n], sig_room.eta[:, :n])
    res = engine.run(room, algorithm, sig, ControllerConfig(L=160, mu=mu, leakage=leakage),
                     frame_size=frame)
    e_ref, u_ref = reference.cfxlms_numpy(room.primary, room.secondary, room.secondary,
                                          sig.x, sig.eta, 160, mu,
                                          decentralized=algorithm == 'dc_fxlms', frame=frame,
                                          leakage=leakage)
    assert np.max(np.abs(res.e - e_ref)) < 1e-9
    assert np.max(np.abs(res.u - u_ref)) < 1e-9


def test_fixed_controller_independent_of_framing(room, sig_room):
    a = engine.run(room, 'wiener', sig_room, frame_size=1)
    b = engine.run(room, 'wiener', sig_room, frame_size=32)
    np.testing.assert_array_equal(a.e, b.e)


def test_c_fxlms_reaches_wiener_on_free_field(freefield):
    sig = plant.make_signals(freefield, 'white', 2000 * 30, seed=2)
    cfg = ControllerConfig(L=32, mu=0.005)
    lms = engine.run(freefield, 'c_fxlms', sig, cfg)
    opt = engine.run(freefield, 'wiener', sig, cfg)
    nr_lms, nr_opt = metrics.nr_db(lms.d, lms.e), metrics.nr_db(opt.d, opt.e)
    assert np.all(nr_opt > 35)  # bounded by the -40 dB background noise
    assert np.all(nr_lms > nr_opt - 1.0), (nr_lms, nr_opt)


def test_wiener_is_the_bound_and_its_prediction_holds(room):
    sig = plant.make_signals(room, 'white', 2000 * 40, seed=3, eta_db=-np.inf)
    cfg = ControllerConfig(L=160)
    opt = engine.run(room, 'wiener', sig, cfg)
    sol = engine.make_controller('wiener', room, cfg, sig.x).solution
    skip = 1000
    measured = np.mean(opt.e[:, skip:] ** 2, axis=1)
    np.testing.assert_allclose(10 * np.log10(measured / sol.e_power), 0, atol=0.5)
    for alg in ('dc_fxlms', 'c_fxlms'):
        res = engine.run(room, alg, sig, cfg)
        assert np.mean(res.e[:, -8000:] ** 2) > 0.9 * np.mean(opt.e[:, -8000:] ** 2)


def _tail_nr(res, frac=0.25):
    n = res.d.shape[1]
    tail = slice(n - int(frac * n), None)
    return metrics.nr_db(res.d[:, tail], res.e[:, tail])


def test_centralized_fxlms_converges_on_room(room):
    # the default (normalized) step on room: within 2 dB of the Wiener bound of the same
    # signals over the last 5 s of 20 (measured: 1.3 dB from it)
    sig = plant.make_signals(room, 'white', 2000 * 20, seed=4)
    res = engine.run(room, 'c_fxlms', sig)
    opt = engine.run(room, 'wiener', sig, ControllerConfig(L=160))
    nr, bound = _tail_nr(res), _tail_nr(opt)
    assert np.all(bound > 20)
    assert np.all(nr > bound - 2.0) and np.all(nr < bound + 0.5), (nr, bound)
    off = engine.run(room, 'off', sig)
    np.testing.assert_allclose(metrics.nr_db(off.d, off.e), 0, atol=0.01)


def test_leakage_decays_the_weights_where_the_error_is_zero(room, sig_room):
    # with a zero error the update is the leakage alone: w(n) = (1 - mu leak')^n w(0),
    # leak' = leakage for an absolute step, about leakage (relative to the regressors'
    # long-term power) for the normalized one
    n, N = 3200, 32
    for cfg, per_sample in ((ControllerConfig(L=64, mu=1e-3, leakage=0.2), 1 - 2e-4),
                            (ControllerConfig(L=64, mu=0.05, leakage=4e-3, normalized=True),
                             1 - 2e-4)):
        for alg in ('dc_fxlms', 'c_fxlms'):
            ctrl = controllers.make(alg, cfg, room)
            W0 = np.random.default_rng(1).standard_normal(ctrl.W.shape)
            ctrl.W[...] = W0
            for b0 in range(0, n, N):
                ctrl.drive(sig_room.x[:, b0:b0 + N])
                ctrl.adapt(np.zeros((room.K, N)))
            ratio = np.linalg.norm(ctrl.W) / np.linalg.norm(W0)
            expect = per_sample ** n
            assert ratio < 1.0, (alg, cfg, ratio)
            if not cfg.normalized:
                np.testing.assert_allclose(ratio, expect, rtol=1e-9)
            else:  # eps and the power's running average make it approximate
                assert abs(np.log(ratio) / np.log(expect) - 1) < 0.2, (alg, ratio, expect)


def test_normalized_and_leaky_variants_converge(freefield):
    # against the Wiener bound of the same run (the -40 dB background noise bounds it),
    # over the last 2.5 s of 10 (measured: 0.3 and 0.6 dB from it)
    sig = plant.make_signals(freefield, 'white', 2000 * 10, seed=5)
    bound = _tail_nr(engine.run(freefield, 'wiener', sig, ControllerConfig(L=32)))
    assert np.all(bound > 35)
    for cfg, margin in ((ControllerConfig(L=32, normalized=True, mu=0.1), 1.0),
                        (ControllerConfig(L=32, mu=0.01, leakage=1e-4), 1.5)):
        nr = _tail_nr(engine.run(freefield, 'c_fxlms', sig, cfg))
        assert np.all(nr > bound - margin), (cfg, nr, bound)


def test_state_round_trip_continues_identically(room, sig_room):
    x, n = sig_room.x, 3000
    a = controllers.make('c_fxlms', ControllerConfig(L=64), room)
    p = plant.Plant(room)
    for b0 in range(0, n, 32):
        sl = slice(b0, b0 + 32)
        u = a.drive(x[:, sl])
        a.adapt(p.error(u, sig_room.d[:, sl]))
    b = controllers.make('c_fxlms', ControllerConfig(L=64), room)
    b.load_state(a.state())
    np.testing.assert_array_equal(a.drive(x[:, n:n + 32]), b.drive(x[:, n:n + 32]))


def test_unknown_algorithm_lists_valid_ones(room):
    with pytest.raises(ControllerError, match='valid ones are') as info:
        controllers.make('fxlms_turbo', ControllerConfig(), room)
    for name in controllers.available():
        assert name in str(info.value)


@pytest.mark.parametrize('kw, message', [
    (dict(L=0), 'L must be a positive integer'),
    (dict(L=-4), 'L must be a positive integer'),
    (dict(L=2.5), 'L must be a positive integer'),
    (dict(mu=-1e-3), 'mu must be'),
    (dict(mu=float('nan')), 'mu must be'),
    (dict(mu=2.5, normalized=True), 'normalized mu'),
    (dict(leakage=1.0), 'leakage'),
])
def test_bad_configs_rejected(kw, message):
    with pytest.raises(ControllerError, match=message):
        ControllerConfig(**kw)


def test_contract_violations(room):
    c = controllers.make('c_fxlms', ControllerConfig(L=16), room)
    with pytest.raises(ControllerError, match='without a preceding drive'):
        c.adapt(np.zeros((2, 4)))
    c.drive(np.zeros((1, 4)))
    with pytest.raises(ControllerError, match='twice'):
        c.drive(np.zeros((1, 4)))
    with pytest.raises(FrameError, match='4 samples'):
        c.adapt(np.zeros((2, 5)))
    with pytest.raises(FrameError, match='NaN'):
        c.adapt(np.full((2, 4), np.nan))
    with pytest.raises(FrameError, match=r'shape \(1, N>=1\)'):
        controllers.make('off', ControllerConfig(), room).drive(np.zeros((2, 4)))


def test_frame_size_validated(room, sig_room):
    with pytest.raises(ValueError, match='frame_size'):
        engine.run(room, 'off', sig_room, frame_size=0)


def test_macs_per_sample(room):
    cfg = ControllerConfig(L=160)
    c = controllers.make('c_fxlms', cfg, room)
    dc = controllers.make('dc_fxlms', cfg, room)
    # drive K*L, filtered references K*K*Ls, updates K*K*L (decentralized: K instead of K*K)
    assert c.macs_per_sample() == 2 * 160 + 4 * (32 + 160)
    assert dc.macs_per_sample() == 2 * 160 + 2 * (32 + 160)


@pytest.mark.parametrize('algorithm', ['dc_fxlms', 'c_fxlms', 'inverse_fxlms'])
def test_a_warmed_controller_runs_as_a_fresh_one(room, sig_room, algorithm):
    """warm (a drive, an update and a skipped update on silence, for a realtime node's
    kernels) leaves nothing behind: the warmed controller's drives and updates on a
    session equal a fresh one's, sample for sample."""
    cfg = ControllerConfig(L=64, normalized=True, mu=0.05)
    fresh, warmed = (controllers.make(algorithm, cfg, room) for _ in range(2))
    warmed.drive(sig_room.x[:, :32])  # some history first: warm must clear it too
    warmed.adapt(sig_room.d[:, :32])
    warmed.warm(16)
    pl = {c: plant.Plant(room) for c in ('fresh', 'warmed')}
    for a in range(0, 3200, 32):
        sl = slice(a, a + 32)
        us = [c.drive(sig_room.x[:, sl]) for c in (fresh, warmed)]
        np.testing.assert_array_equal(us[0], us[1])
        for c, u, k in ((fresh, us[0], 'fresh'), (warmed, us[1], 'warmed')):
            c.adapt(pl[k].error(u, sig_room.d[:, sl], sig_room.eta[:, sl]))
    assert np.any(us[0])
