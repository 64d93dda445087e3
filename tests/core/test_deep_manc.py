"""Deep MANC: a fixed causal CRN controller trained through the known paths."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from anc_core import checkpoint, cli, controllers, engine, metrics, plant
from anc_core.controllers import ControllerConfig, ControllerError
from anc_core.deep_manc import infer, train
from anc_core.deep_manc.model import DeepMANC, DeepMANCConfig
from anc_core.experiments import fig5

TINY = dict(C=8, dilations=(1, 2, 4, 8), H=8, groups=2, lstm_layers=1)
SMALL = train.TrainConfig(epochs=12, steps_per_epoch=10, batch=8, T=256, ctx=64,
                          lr=1e-2, patience=12, train_seconds=20.0, val_seconds=4.0, seed=2)


@pytest.fixture(scope='module')
def ff_model(tmp_path_factory, freefield):
    cfg = train.default_config(freefield, **TINY)
    model, info = train.train(freefield, cfg, SMALL, noise_kind='car', progress=False)
    d = train.save(model, info, freefield, tmp_path_factory.mktemp('ff_deep_manc'))
    return model, info, d


def _random_model(seed=0, **kw):
    torch.manual_seed(seed)
    m = DeepMANC(DeepMANCConfig(**{**TINY, **kw}))
    torch.nn.init.normal_(m.out.weight, std=0.3)  # the output layer starts at zero
    return m.eval()


def _net(model):
    return infer.DeepMANCInference(train.tensors_of(model), dataclasses.asdict(model.cfg))


def test_trained_network_reduces_error_power_on_its_paths(ff_model, freefield):
    _, info, d = ff_model
    # a fresh session (another seed than training and validation), background noise on
    sig = plant.make_signals(freefield, 'car', 16000, seed=77, eta_db=-40.0)
    res = engine.run(freefield, 'deep_manc', sig, ControllerConfig(model_dir=str(d)))
    off = engine.run(freefield, 'off', sig)
    nr = metrics.nr_db(res.d, res.e, tail=0.5)
    assert np.all(nr > 6.0), nr  # at least a 4-fold drop of error power at every mic
    assert np.all(metrics.nr_db(off.d, off.e, tail=0.5) < 0.1)
    assert info['best_val_db'] < info['init_val_db'] - 6.0
    assert res.mu == 0.0


def test_drive_is_causal_for_an_impulse_in_the_reference():
    net = _net(_random_model())
    rng = np.random.default_rng(1)
    x = rng.standard_normal((1, 600))
    base = net(x)
    for n0 in (0, 1, 137, 599):
        xi = x.copy()
        xi[0, n0] += 1.0
        net.reset()
        diff = net(xi) - base
        net.reset()
        assert np.all(diff[:, :n0] == 0.0), f'drive changed before the impulse at {n0}'
        assert np.max(np.abs(diff[:, n0:])) > 1e-4  # and it does respond from n0 on
    np.testing.assert_array_equal(_net(_random_model()).model.out.weight.detach().numpy(),
                                  net.model.out.weight.detach().numpy())


def test_frame_by_frame_equals_whole_signal():
    net = _net(_random_model(seed=3))
    x = np.random.default_rng(2).standard_normal((1, 1500))
    whole = net(x)
    scale = np.sqrt(np.mean(whole ** 2))
    for frame in (1, 7, 32, 333):
        net.reset()
        out = np.hstack([net(x[:, i:i + frame]) for i in range(0, x.shape[1], frame)])
        np.testing.assert_allclose(out, whole, rtol=0, atol=1e-5 * scale)


def test_state_round_trip_continues_the_stream():
    net = _net(_random_model(seed=4))
    x = np.random.default_rng(3).standard_normal((1, 800))
    whole = net(x)
    net.reset()
    net(x[:, :300])
    st = net.state()
    other = _net(_random_model(seed=4))
    other.load_state(st)
    np.testing.assert_allclose(other(x[:, 300:]), whole[:, 300:], rtol=0,
                               atol=1e-5 * np.sqrt(np.mean(whole ** 2)))
    with pytest.raises(ValueError, match='state'):
        other.load_state({})


def test_engine_fast_path_equals_frame_loop(ff_model, freefield):
    _, _, d = ff_model
    sig = plant.make_signals(freefield, 'car', 3000, seed=5)
    cfg = ControllerConfig(model_dir=str(d))
    fused = engine.run(freefield, 'deep_manc', sig, cfg)
    # float32 inference: equal up to float32 rounding of the signal level
    tol_u, tol_e = (1e-5 * np.sqrt(np.mean(v ** 2)) for v in (fused.u, fused.d))
    for frame in (1, 32):
        loop = engine.run(freefield, 'deep_manc', sig, cfg, frame_size=frame, fused=False)
        np.testing.assert_allclose(loop.u, fused.u, rtol=0, atol=tol_u)
        np.testing.assert_allclose(loop.e, fused.e, rtol=0, atol=tol_e)
    assert np.all(metrics.nr_db(fused.d, fused.e) > 3)  # the comparison is not of zeros


def test_error_is_not_used(ff_model, freefield):
    _, _, d = ff_model
    x = np.random.default_rng(6).standard_normal((1, 64))
    a = controllers.make('deep_manc', ControllerConfig(model_dir=str(d)), freefield)
    b = controllers.make('deep_manc', ControllerConfig(model_dir=str(d), mu=0.5), freefield)
    a.drive(x[:, :32])
    a.adapt(np.zeros((2, 32)))
    b.drive(x[:, :32])
    b.adapt(1e3 * np.ones((2, 32)))
    np.testing.assert_array_equal(a.drive(x[:, 32:]), b.drive(x[:, 32:]))
    assert b.mu == 0.0


def test_safetensors_round_trip_gives_the_same_outputs(ff_model, freefield):
    model, _, d = ff_model
    x = np.random.default_rng(0).standard_normal((1, 400))
    with torch.no_grad():
        ref = model(torch.tensor(x[None], dtype=torch.float32))[0][0].numpy()
    net = infer.load(d, freefield)
    np.testing.assert_allclose(net(x), ref, rtol=0, atol=1e-6 * np.abs(ref).max())
    assert not list(d.glob('*.pt')) and not list(d.glob('*.pkl'))
    meta = json.loads((d / 'deep_manc.json').read_text())
    assert meta['paths_sha256'] == freefield.digest() and meta['noise'] == 'car'
    assert meta['curve'][0]['epoch'] == 0 and len(meta['curve']) == meta['epochs_run'] + 1


def test_path_hash_mismatch_refused(ff_model, room):
    _, _, d = ff_model
    with pytest.raises(checkpoint.CheckpointError, match='trained for path set'):
        infer.load(d, room)
    with pytest.raises(ControllerError, match='trained for path set'):
        controllers.make('deep_manc', ControllerConfig(model_dir=str(d)), room)
    ctrl = controllers.make('deep_manc', ControllerConfig(model_dir=str(d),
                                                          allow_model_mismatch=True), room)
    assert ctrl.drive(np.zeros((1, 8))).shape == (2, 8)


def test_corrupt_or_missing_checkpoint_gives_clear_error(tmp_path, ff_model, freefield):
    _, _, d = ff_model
    with pytest.raises(ControllerError, match='no deep_manc checkpoint'):
        controllers.make('deep_manc', ControllerConfig(model_dir=str(tmp_path)), freefield)
    bad = tmp_path / 'bad'
    bad.mkdir()
    meta = json.loads((d / 'deep_manc.json').read_text())
    meta['config']['C'] = 12  # tensors no longer fit
    (bad / 'deep_manc.json').write_text(json.dumps(meta))
    (bad / 'deep_manc.safetensors').write_bytes((d / 'deep_manc.safetensors').read_bytes())
    with pytest.raises(checkpoint.CheckpointError, match='inconsistent'):
        infer.load(bad, freefield)


def test_macs_count_every_weight_once():
    m = _random_model(dilations=(1, 3), lstm_layers=2, groups=4, H=16)
    weights = sum(p.numel() for n, p in m.named_parameters() if 'bias' not in n)
    assert m.cfg.macs_per_sample() == weights
    assert m.cfg.receptive_field == 1 + 2 * 4


def test_registry_order_and_fig5_treats_it_as_fixed():
    names = controllers.available()
    assert names.index('inverse_fxlms') < names.index('deep_manc') < names.index('decnet_lms')
    assert controllers.REGISTRY['deep_manc'].default_mu == 0.0
    assert 'deep_manc' in fig5.methods()


def test_config_validates():
    with pytest.raises(ValueError, match='multiples of groups'):
        DeepMANCConfig(C=6, groups=4)
    with pytest.raises(ValueError, match='dilations'):
        DeepMANCConfig(dilations=())


def test_cli_train_writes_safetensors_and_json(tmp_path, capsys):
    out = tmp_path / 'm'
    rc = cli.main(['train', 'deep_manc', '--paths', 'freefield', '--noise', 'white', '--out',
                   str(out), '--epochs', '1', '--seed', '4'])
    assert rc == 0
    meta = json.loads((out / 'deep_manc.json').read_text())
    assert meta['noise'] == 'white' and meta['epochs_run'] == 1
    assert meta['config']['K'] == 2 and meta['latency_samples'] == 0
    assert (out / 'deep_manc.safetensors').is_file()
    assert 'MAC/sample' in capsys.readouterr().out
