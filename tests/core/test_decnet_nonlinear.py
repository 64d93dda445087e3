"""The networks trained through the loudspeakers' curve: the torch curve equal to the
plant's, the curve a network sees scale-free, the cache keyed by it (the linear key as it
was), DecNet trained through SEF decoupling the nonlinear plant better than the
linear-trained one, Deep MANC trained through it, and the controllers building on the
network of the session's curve."""

import dataclasses

import numpy as np
import pytest
import torch

from anc_core import controllers, engine, loudspeaker, plant
from anc_core.controllers import ControllerConfig, ControllerContext
from anc_core.decnet import config, report, speaker, train
from anc_core.decnet.infer import DecNetInference
from anc_core.fitting import tensors_of

TC = train.TrainConfig(epochs=6, steps_per_epoch=10, batch=8, T=256, lr=3e-4, patience=6,
                       seed=2)


def _unit(ps, spec):
    return loudspeaker.unit_curve(engine.resolve_loudspeaker(spec, ps))


@pytest.mark.parametrize('spec', ['sef:0.5', 'sef:5', 'tanh:2,0.5', 'clip:1.5'])
def test_torch_curve_equals_the_plants(spec):
    ls = loudspeaker.parse(spec).resolved(0.3)
    u = np.linspace(-2, 2, 401)
    got = speaker.curve(torch.tensor(u, dtype=torch.float64), ls).numpy()
    np.testing.assert_allclose(got, ls.apply(u), rtol=1e-12, atol=1e-15)
    # differentiable: the slope at 0 is 1
    z = torch.zeros(1, dtype=torch.float64, requires_grad=True)
    speaker.curve(z, ls).sum().backward()
    assert float(z.grad[0]) == pytest.approx(1.0)
    assert speaker.curve(torch.ones(3), loudspeaker.LINEAR) is not None


def test_the_curve_a_network_sees_is_scale_free(room):
    sig = plant.make_signals(room, 'white', 4000, seed=1)
    a = loudspeaker.unit_curve(engine.resolve_loudspeaker('sef:3', room, sig.x),
                               controllers.reference_level(np.std(sig.x, axis=1)))
    b = loudspeaker.unit_curve(engine.resolve_loudspeaker('sef:3', room, 30 * sig.x),
                               controllers.reference_level(30 * np.std(sig.x, axis=1)))
    assert a == b and a.absolute_spec() == b.absolute_spec()
    assert loudspeaker.unit_curve('') is None and loudspeaker.unit_curve(None) is None
    with pytest.raises(loudspeaker.LoudspeakerError, match='u_ref'):
        loudspeaker.unit_curve('sef:3')  # unresolved: no scale yet


def test_cache_key_holds_the_curve_and_the_linear_key_is_unchanged(room):
    cfg = config.default_config(room)
    tc = train.TrainConfig()
    lin = config.cache_key(room, cfg, tc)
    assert config.cache_key(room, cfg, tc, curve=None) == lin
    keys = {config.cache_key(room, cfg, tc, curve=_unit(room, s)) for s in
            ('sef:5', 'sef:3', 'sef:3@2x', 'tanh:2,0.5')}
    assert len(keys) == 4 and lin not in keys


def _joint_residual(model, ps, curve):
    net = DecNetInference(tensors_of(model), dataclasses.asdict(model.cfg))
    rep = report.decoupling_report(net, ps, curve=curve)
    return rep, float(np.mean(rep['joint_residual_db']))


def test_decnet_trained_through_sef_decouples_the_nonlinear_plant_better(room):
    curve = _unit(room, 'sef:3')
    cfg = config.default_config(room)
    lin_model, _ = train.train(room, cfg, TC, progress=False)
    nl_model, info = train.train(room, cfg, TC, progress=False, curve=curve)
    assert info['loudspeaker']['absolute_spec'] == curve.absolute_spec()
    lin_rep, lin = _joint_residual(lin_model, room, curve)
    nl_rep, nl = _joint_residual(nl_model, room, curve)
    # through the curve at the session's level: less residual with all inputs at once,
    # and in the direct paths one at a time
    assert nl < lin - 0.2, (nl, lin)
    assert np.mean(nl_rep['direct_residual_db']) < np.mean(lin_rep['direct_residual_db'])
    # the curve costs the linear-trained network decoupling: what there is to learn
    plain = report.decoupling_report(
        DecNetInference(tensors_of(lin_model), dataclasses.asdict(lin_model.cfg)), room)
    assert np.mean(plain['direct_residual_db']) < np.mean(lin_rep['direct_residual_db'])


def test_the_controller_trains_and_loads_the_network_of_its_curve(room, monkeypatch,
                                                                  tmp_path):
    monkeypatch.setenv('ANC_CACHE_DIR', str(tmp_path))
    sig = plant.make_signals(room, 'white', 6000, seed=4)
    curve = engine.resolve_loudspeaker('sef:5', room, sig.x)
    rms = np.std(sig.x, axis=1)
    cls = controllers.REGISTRY['decnet_lms']
    cfg = ControllerConfig()
    assert cls.needs_training(cfg, room, curve, rms)
    cls.prepare(cfg, room, curve, rms)
    assert not cls.needs_training(cfg, room, curve, rms)
    assert cls.needs_training(cfg, room)  # the linear network is another one
    ctrl = controllers.make('decnet_lms', cfg, ControllerContext(
        room, reference_rms=rms, loudspeaker=curve))
    meta = ctrl.decoupler.meta
    # its output passes the curve's exact inverse: the network was trained through what
    # the plant then does, the loudspeaker's range
    level = controllers.reference_level(rms)
    assert meta['loudspeaker']['absolute_spec'] == loudspeaker.unit_curve(
        curve.range_clip(), level).absolute_spec()
    assert ctrl.out_inverse[0] != 0
    # without the inverse: trained through the curve itself
    plain = ControllerConfig(speaker_inverse=False)
    assert cls.needs_training(plain, room, curve, rms)
    cls.prepare(plain, room, curve, rms)
    bare = controllers.make('decnet_lms', plain, ControllerContext(
        room, reference_rms=rms, loudspeaker=curve))
    assert bare.decoupler.meta['loudspeaker']['absolute_spec'] == loudspeaker.unit_curve(
        curve, level).absolute_spec()
    assert bare.out_inverse[0] == 0
    # the decoupled plant and the adaptation band were measured through the curve
    assert 'decoupling_db_without_curve' in meta and meta['decoupled_plant']['band_hz']
    # an engine session with the curve unknown to the controller trains the linear one
    res = engine.run(room, 'decnet_lms', sig, loudspeaker=curve, known_loudspeaker=False)
    assert np.all(np.isfinite(res.e))
    assert not cls.needs_training(cfg, room)


@pytest.mark.parametrize('alg', ['decnet_lms', 'inverse_fxlms'])
@pytest.mark.parametrize('frame', [1, 32])
def test_decoupled_with_the_inverse_fused_equals_frame_loop(room, alg, frame):
    sig = plant.make_signals(room, 'white', 4000, seed=6)
    runs = [engine.run(room, alg, sig, frame_size=frame, loudspeaker='sef:2', fused=f)
            for f in (True, False)]
    np.testing.assert_array_equal(runs[0].e, runs[1].e)
    np.testing.assert_array_equal(runs[0].u, runs[1].u)
    # the drive passed the inverse: it reaches beyond what the loudspeaker plays
    curve = runs[0].loudspeaker
    assert np.max(np.abs(runs[0].u)) > curve.peak


def test_the_inverse_recovers_what_the_curve_costs(room):
    sig = plant.make_signals(room, 'white', 2000 * 20, seed=7)

    def nr(res):
        n = res.e.shape[1]
        d, e = res.d[:, n - n // 10:], res.e[:, n - n // 10:]
        return 10 * np.log10(np.sum(d ** 2) / np.sum(e ** 2))

    for alg in ('inverse_fxlms', 'decnet_lms'):
        linear = nr(engine.run(room, alg, sig))
        bare = nr(engine.run(room, alg, sig, ControllerConfig(speaker_inverse=False),
                             loudspeaker='sef:10'))
        inv = nr(engine.run(room, alg, sig, loudspeaker='sef:10'))
        # at eta^2 10 the drive sits below the loudspeaker's range: the exact inverse gives
        # back most of what the curve costs
        assert inv > bare + 1.0 and inv > linear - 1.5, (alg, linear, bare, inv)


def test_speaker_inverse_must_be_a_bool():
    with pytest.raises(controllers.ControllerError, match='speaker_inverse'):
        ControllerConfig(speaker_inverse='yes')


def test_deep_manc_trains_through_the_curve(room):
    from anc_core.deep_manc import train as dm_train

    curve = _unit(room, 'sef:1')
    tc = dm_train.TrainConfig(epochs=12, steps_per_epoch=10, batch=8, T=256, ctx=64,
                              lr=1e-2, train_seconds=20.0, val_seconds=5.0, val_batch=8)
    cfg = dm_train.default_config(room, C=8, H=16)
    x, d = dm_train.signals(room, 'car', 10.0, seed=9)
    lin_model, _ = dm_train.train(room, cfg, tc, progress=False)
    nl_model, info = dm_train.train(room, cfg, tc, progress=False, curve=curve)
    assert info['loudspeaker']['absolute_spec'] == curve.absolute_spec()
    skip = room.fs // 2

    def nr(model, c):
        e = dm_train.error_signal(model, room, x, d, c)[:, skip:]
        return 10 * np.log10(np.mean(d[:, skip:] ** 2) / np.mean(e ** 2))

    # the curve costs the linear-trained network; the one trained through it wins part back
    assert nr(lin_model, curve) < nr(lin_model, None) - 1.0
    assert nr(nl_model, curve) > nr(lin_model, curve) + 0.4
    keys = {dm_train.cache_key(room, cfg, tc, 'car', c) for c in (None, curve)}
    assert len(keys) == 2
    assert dm_train.cache_key(room, cfg, tc, 'car') == dm_train.cache_key(room, cfg, tc,
                                                                          'car', None)
