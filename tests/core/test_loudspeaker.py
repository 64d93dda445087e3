"""Nonlinear loudspeakers: the curves against their formulas, the linear limit bit for bit,
the level stated scale-free, frame-wise equal to fused, the oracle inverse, bad specs."""

import dataclasses
import math

import numpy as np
import pytest
from scipy import special

from anc_core import engine, loudspeaker, metrics, plant
from anc_core.loudspeaker import LoudspeakerError
from anc_core.session import SessionConfig, SessionError


@pytest.fixture(scope='module')
def sig_room(room):
    return plant.make_signals(room, 'white', 8000, seed=3)


def test_sef_tanh_clip_equal_their_formulas():
    u = np.linspace(-3.0, 3.0, 601)
    c = 0.37
    for eta2 in (0.1, 0.5, 1.0, 10.0):
        eta = math.sqrt(eta2)
        want = c * eta * math.sqrt(math.pi / 2) * special.erf(u / c / (math.sqrt(2) * eta))
        got = loudspeaker.parse(f'sef:{eta2}').resolved(c).apply(u)
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-15)
        # the SEF is the integral of exp(-z^2 / (2 eta^2)): slope 1 at 0
        small = loudspeaker.parse(f'sef:{eta2}').resolved(c).apply(np.array([1e-7 * c]))
        assert small[0] == pytest.approx(1e-7 * c, rel=1e-9)
    np.testing.assert_allclose(loudspeaker.parse('tanh:2,0.5').resolved(c).apply(u),
                               c * 2 * np.tanh(0.5 * u / c), rtol=1e-14)
    np.testing.assert_allclose(loudspeaker.parse('clip:1.5').resolved(c).apply(u),
                               np.clip(u, -1.5 * c, 1.5 * c), rtol=1e-15)


def test_inverse_undoes_the_curve_inside_its_range():
    for spec in ('sef:0.5', 'sef:5', 'tanh:1.2,0.8', 'clip:2'):
        ls = loudspeaker.parse(spec).resolved(0.2)
        u = np.linspace(-1, 1, 181) * min(1.5 * ls.knee, 0.95 * ls.peak)
        back = ls.inverse(ls.apply(u))
        np.testing.assert_allclose(back, u, rtol=1e-9, atol=1e-12 * ls.scale)
        # beyond the range the inverse is finite: the largest drive it can use
        far = ls.inverse(np.array([10 * ls.peak, -10 * ls.peak]))
        assert np.all(np.isfinite(far)) and far[0] == -far[1] > 0


def test_linear_limit_is_bit_for_bit(room, sig_room):
    lin = engine.run(room, 'c_fxlms', sig_room, frame_size=1)
    for spec in ('sef:inf', 'linear', ''):
        res = engine.run(room, 'c_fxlms', sig_room, frame_size=1, loudspeaker=spec)
        np.testing.assert_array_equal(res.e, lin.e)
    pl = plant.Plant(room, loudspeaker=loudspeaker.parse('sef:inf'))
    e = pl.error(sig_room.x[:, :64].repeat(2, axis=0) * 0 + 0.1, np.zeros((2, 64)))
    e0 = plant.Plant(room).error(np.full((2, 64), 0.1), np.zeros((2, 64)))
    np.testing.assert_array_equal(e, e0)


def test_the_curve_saturates_the_plant(room, sig_room):
    ls = loudspeaker.parse('clip:0.5').resolved(1.0)
    u = np.stack([np.linspace(-2, 2, 64), np.zeros(64)])
    e = plant.Plant(room, loudspeaker=ls).error(u, np.zeros((2, 64)))
    e_lin = plant.Plant(room).error(np.clip(u, -0.5, 0.5), np.zeros((2, 64)))
    np.testing.assert_allclose(e, e_lin, rtol=0, atol=1e-15)


@pytest.mark.parametrize('algorithm', ['c_fxlms', 'dc_fxlms', 'inverse_fxlms',
                                       'oracle_inverse'])
@pytest.mark.parametrize('frame', [1, 32])
def test_fused_equals_frame_loop_through_the_curve(room, sig_room, algorithm, frame):
    kw = dict(frame_size=frame, loudspeaker='sef:2')
    fused = engine.run(room, algorithm, sig_room, **kw)
    loop = engine.run(room, algorithm, sig_room, fused=False, **kw)
    np.testing.assert_array_equal(fused.e, loop.e)
    np.testing.assert_array_equal(fused.u, loop.u)


def test_level_is_scale_free(room):
    """The same curve at its default level on a 10x louder reference and 10x weaker
    secondary paths: the same NR (the knee sits at the same place against the drive)."""
    sig = plant.make_signals(room, 'white', 20000, seed=5)
    base = engine.run(room, 'c_fxlms', sig, frame_size=32, loudspeaker='sef:3')
    loud = dataclasses.replace(room, secondary=room.secondary * 0.1)
    sig10 = plant.Signals(sig.x * 10, sig.d * 10, sig.eta * 10)
    res = engine.run(loud, 'c_fxlms', sig10, frame_size=32, loudspeaker='sef:3')
    assert res.loudspeaker.u_ref == pytest.approx(100 * base.loudspeaker.u_ref, rel=1e-9)
    nr0, nr1 = metrics.nr_db(base.d, base.e), metrics.nr_db(res.d, res.e)
    np.testing.assert_allclose(nr1, nr0, atol=0.05)
    # and the curve really bites at this level: a linear plant does better
    lin = engine.run(room, 'c_fxlms', sig, frame_size=32)
    assert np.all(metrics.nr_db(lin.d, lin.e) > nr0 + 1.0)


def test_oracle_inverse_recovers_the_knee(room):
    """On the knee (sef eta^2 = 5 at the reference level) the exact pre-inverse brings
    c_fxlms most of the way back to what it reaches on the linear plant."""
    sig = plant.make_signals(room, 'white', 40000, seed=1)

    def nr(alg, spec):
        r = engine.run(room, alg, sig, frame_size=1, loudspeaker=spec)
        return float(metrics.nr_db(r.d.reshape(1, -1), r.e.reshape(1, -1))[0])

    lin, sat, orc = nr('c_fxlms', ''), nr('c_fxlms', 'sef:5'), nr('oracle_inverse', 'sef:5')
    assert lin - sat > 3.0, (lin, sat)
    assert orc - sat > 0.5 * (lin - sat), (lin, sat, orc)
    with pytest.raises(Exception, match='curve known'):
        engine.run(room, 'oracle_inverse', sig, frame_size=32, loudspeaker='sef:5',
                   known_loudspeaker=False)


@pytest.mark.parametrize('spec, message', [
    ('sef:0', 'finite numbers > 0'), ('sef:-1', 'finite numbers > 0'),
    ('sef:nan', 'NaN'), ('sef:x', 'not a number'), ('cubic:1', 'unknown form'),
    ('tanh:1', 'takes 2'), ('clip:inf', 'finite numbers > 0'), ('sef:1@', 'nothing after'),
    ('sef:1@two', 'must be Nx'), ('sef:1@0x', 'level'), ('sef:1@abs:-2', 'absolute'),
    ('sef', 'unknown form')])
def test_bad_specs_refused_with_a_reason(spec, message):
    with pytest.raises(LoudspeakerError, match=message):
        loudspeaker.parse(spec)


def test_spec_round_trip_and_summary():
    for spec in ('sef:0.5', 'tanh:2,0.25@2x', 'clip:1.5@abs', 'sef:10@abs:0.3', 'linear'):
        ls = loudspeaker.parse(spec)
        assert loudspeaker.parse(ls.spec()) == loudspeaker.parse(ls.spec())
        assert loudspeaker.parse(ls.spec()).spec() == ls.spec()
    ls = loudspeaker.parse('sef:0.5@2x').resolved(0.3)
    assert ls.scale == pytest.approx(0.15)
    back = loudspeaker.parse(ls.absolute_spec())
    assert back.kernel_args()[0] == ls.kernel_args()[0]
    np.testing.assert_array_equal(back.kernel_args()[1], ls.kernel_args()[1])
    s = ls.summary()
    assert s['u_ref'] == 0.3 and s['knee'] == pytest.approx(0.15 * math.sqrt(0.5))
    r = ls.drive_ratio(np.full((2, 10), 0.15 * math.sqrt(0.5)))
    assert r['rms_over_knee'] == pytest.approx(1.0)


def test_session_config_carries_the_loudspeaker(room):
    cfg = SessionConfig.for_paths(room, 32, loudspeaker='sef:5', loudspeaker_u_ref=0.2)
    assert SessionConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(SessionError, match='loudspeaker'):
        SessionConfig.for_paths(room, 32, loudspeaker='sef:-5')
    with pytest.raises(SessionError, match='loudspeaker_u_ref'):
        SessionConfig.for_paths(room, 32, loudspeaker='sef:5', loudspeaker_u_ref=math.nan)


def test_guarded_runtime_plays_the_same_plant(room, sig_room):
    res, rt = engine.run_guarded(room, 'c_fxlms', sig_room, frame_size=32,
                                 loudspeaker='sef:2')
    ref = engine.run(room, 'c_fxlms', sig_room, frame_size=32, loudspeaker='sef:2')
    assert res.loudspeaker.u_ref == pytest.approx(ref.loudspeaker.u_ref, rel=1e-12)
    np.testing.assert_allclose(res.e, ref.e, rtol=0, atol=1e-12)
