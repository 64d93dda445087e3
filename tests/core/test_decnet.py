import json

import numpy as np
import pytest
import torch

from anc_core import controllers, engine, fitting, inverse, metrics, pathsets, plant
from anc_core.controllers import ControllerConfig, ControllerError
from anc_core.decnet import checkpoint, train
from anc_core.decnet.model import DecNet
from anc_core.decnet.report import decoupling_report

SMALL = train.TrainConfig(epochs=3, steps_per_epoch=5, batch=4, T=128, seed=3)


@pytest.fixture(scope='module')
def ff_model(tmp_path_factory, freefield):
    cfg = train.default_config(freefield, D=16, H=32)
    model, info = train.train(freefield, cfg, SMALL, progress=False)
    d = train.save(model, info, freefield, tmp_path_factory.mktemp('ff_decnet'))
    return model, info, d


def test_decnet_reproduces_delayed_input_on_free_field(ff_model, freefield):
    _, info, d = ff_model
    net = checkpoint.load(d, freefield)
    rep = decoupling_report(net, freefield, n=4096)
    assert max(rep['direct_residual_db']) < -20
    assert max(rep['crosstalk_db']) < -20
    assert info['best_val_db'] < -20


def test_training_from_random_init_lowers_the_loss(freefield):
    cfg = train.default_config(freefield, D=16, H=32)
    tc = train.TrainConfig(epochs=5, steps_per_epoch=20, batch=8, T=128, lr=1e-2, seed=1)
    _, info = train.train(freefield, cfg, tc, progress=False, init='random')
    assert info['best_val_db'] < info['init_val_db'] - 3


def test_training_is_deterministic(freefield):
    cfg = train.default_config(freefield, D=8, H=16)
    a, _ = train.train(freefield, cfg, SMALL, progress=False)
    b, _ = train.train(freefield, cfg, SMALL, progress=False)
    for k, v in fitting.tensors_of(a).items():
        np.testing.assert_array_equal(v, fitting.tensors_of(b)[k])


def test_safetensors_round_trip_rebuilds_the_same_outputs(ff_model, freefield):
    model, _, d = ff_model
    rng = np.random.default_rng(0)
    y = 0.05 * rng.standard_normal((2, 200))
    with torch.no_grad():
        ref = model(torch.tensor(y[None], dtype=torch.float32))[0].numpy()
    for frame in (1, 5, 32, 200):
        net = checkpoint.load(d, freefield)
        out = np.hstack([net(y[:, i:i + frame]) for i in range(0, 200, frame)])
        np.testing.assert_allclose(out, ref, atol=1e-6 * 0.05 * 50, rtol=1e-4)
    assert not list(d.glob('*.pt')) and not list(d.glob('*.pkl'))


def test_path_hash_mismatch_refused(ff_model, room):
    _, _, d = ff_model
    with pytest.raises(checkpoint.CheckpointError, match='trained for path set'):
        checkpoint.load(d, room)
    checkpoint.load(d, room, allow_mismatch=True)
    with pytest.raises(ControllerError, match='trained for path set'):
        controllers.make('decnet_lms', ControllerConfig(model_dir=str(d)), room)


def test_corrupt_checkpoint_gives_clear_error(tmp_path, ff_model):
    _, _, d = ff_model
    bad = tmp_path / 'bad'
    bad.mkdir()
    (bad / 'decnet.json').write_text((d / 'decnet.json').read_text())
    (bad / 'decnet.safetensors').write_bytes(b'\x00garbage')
    with pytest.raises(checkpoint.CheckpointError, match='not a readable safetensors'):
        checkpoint.load(bad)
    with pytest.raises(checkpoint.CheckpointError, match='no decnet checkpoint'):
        checkpoint.load(tmp_path / 'empty')


def test_tau_must_be_below_primary_delay(freefield):
    pd = train.primary_delay(freefield)
    with pytest.raises(ValueError, match='must be less than the primary direct-path delay'):
        train.default_config(freefield, tau=pd)
    with pytest.raises(ControllerError, match='primary'):
        controllers.make('inverse_fxlms', ControllerConfig(tau=pd), freefield)


def test_decnet_lms_converges_to_wiener_on_free_field(ff_model, freefield):
    _, _, d = ff_model
    sig = plant.make_signals(freefield, 'white', 2000 * 20, seed=4)
    cfg = ControllerConfig(L=32, mu=0.002, model_dir=str(d))
    res = engine.run(freefield, 'decnet_lms', sig, cfg)
    opt = engine.run(freefield, 'wiener', sig, ControllerConfig(L=32))
    # Wiener cancels the free field exactly: both are bounded by the -40 dB background.
    nr_lms, nr_opt = metrics.nr_db(res.d, res.e), metrics.nr_db(opt.d, opt.e)
    assert np.all(nr_opt > 35)
    assert np.all(nr_lms > nr_opt - 3.0), (nr_lms, nr_opt)


@pytest.mark.parametrize('alg', ['decnet_lms', 'inverse_fxlms'])
@pytest.mark.parametrize('frame', [1, 5])
def test_decoupled_fused_equals_frame_loop(ff_model, freefield, alg, frame):
    _, _, d = ff_model
    sig = plant.make_signals(freefield, 'white', 3000, seed=5)
    cfg = ControllerConfig(L=32, mu=0.002, model_dir=str(d))
    a = engine.run(freefield, alg, sig, cfg, frame_size=frame, fused=True)
    b = engine.run(freefield, alg, sig, cfg, frame_size=frame, fused=False)
    np.testing.assert_array_equal(a.e, b.e)


def test_decnet_lms_update_is_eq18(ff_model, freefield):
    # One frame by hand: w_k <- w_k - mu e_k(n) x(n - tau - i), no prefiltering.
    _, _, d = ff_model
    c = controllers.make('decnet_lms', ControllerConfig(L=8, mu=0.1, model_dir=str(d)),
                         freefield)
    rng = np.random.default_rng(0)
    x = rng.standard_normal((1, 40))
    e = rng.standard_normal((2, 40))
    c.drive(x)
    c.adapt(e)
    W = np.zeros((2, 8))
    xp = np.r_[np.zeros(c.tau + 8), x[0]]  # x(m) = xp[m + tau + 8]
    for n in range(40):
        reg = np.array([xp[n + 8 - i] for i in range(8)])  # x(n - tau - i)
        W -= 0.1 * e[:, n:n + 1] * reg[None, :]
    np.testing.assert_allclose(c.state()['W'][:, 0, :], W, atol=1e-12)


def test_inverse_filters_are_a_delayed_identity_on_free_field(freefield):
    S = freefield.secondary
    H = inverse.freq_inverse(S, 64, 8, beta=1e-4)
    comb = np.zeros((2, 2, S.shape[-1] + 63))
    for k in range(2):
        for j in range(2):
            comb[k, j] = sum(np.convolve(S[k, l], H[l, j]) for l in range(2))
    target = np.zeros_like(comb)
    target[0, 0, 8] = target[1, 1, 8] = 1.0
    err_db = 10 * np.log10(np.sum((comb - target) ** 2, axis=-1))
    assert np.all(err_db < -30), err_db
    ctrl = controllers.make('inverse_fxlms', ControllerConfig(tau=8), freefield)
    rep = decoupling_report(ctrl.decoupler, freefield)
    assert max(rep['direct_residual_db'] + rep['crosstalk_db']) < -30


def test_macs_reported(ff_model, freefield):
    _, _, d = ff_model
    c = controllers.make('decnet_lms', ControllerConfig(L=160, model_dir=str(d)), freefield)
    K, D, H = 2, 16, 32
    assert c.macs_per_sample() == 2 * K * 160 + K * K * (D * H + 2 * H)
    assert DecNet(train.default_config(freefield)).cfg.macs_per_sample() == 4 * (32 * 512
                                                                               + 1024)


def test_decoupled_plant_report_on_free_field_is_flat(ff_model, freefield):
    """decnet.json carries the decoupled plant per frequency; on the free field it is the
    target delay: flat, in phase, with a positive margin and no band to cut."""
    _, _, d = ff_model
    dp = json.loads((d / 'decnet.json').read_text())['decoupled_plant']
    f = np.array(dp['f_hz'])
    band = (f > 20) & (f < 0.45 * freefield.fs)
    assert np.abs(np.array(dp['direct_db'])[:, band]).max() < 0.5
    assert np.abs(np.array(dp['direct_phase_error_deg'])[:, band]).max() < 5
    assert min(dp['margin']) > 0 and dp['stability'].startswith('stable')
    assert dp['band_hz'] == [0.0, freefield.fs / 2]
    assert (d / 'decoupling.png').stat().st_size > 10_000
    c = controllers.make('decnet_lms', ControllerConfig(model_dir=str(d)), freefield)
    assert c.band == (0.0, freefield.fs / 2)  # nothing to cut: no filter
    # the band read from decnet.json is the one measured afresh
    from anc_core import decoupling
    rep = decoupling.decoupled_plant(checkpoint.load(d, freefield), freefield)
    assert decoupling.adaptation_band(rep['f'], rep['margin'], freefield.fs) == c.band


def test_a_band_stored_by_an_older_rule_is_measured_afresh(ff_model, freefield, tmp_path):
    """decnet_lms reads the band stored in decnet.json only when the current rule chose
    it; a band an older rule stored is measured afresh (here the free field's whole
    axis, not the stored 100-500 Hz)."""
    import shutil

    from anc_core import decoupling
    _, _, d = ff_model
    for rule, want in ((decoupling.BAND_RULE, (100.0, 500.0)),
                       (decoupling.BAND_RULE - 1, (0.0, freefield.fs / 2)), (None, None)):
        m = tmp_path / f'rule-{rule}'
        shutil.copytree(d, m)
        meta = json.loads((m / 'decnet.json').read_text())
        plant = dict(meta['decoupled_plant'], band_hz=[100.0, 500.0])
        if rule is None:
            plant.pop('band_rule', None)
            want = (0.0, freefield.fs / 2)
        else:
            plant['band_rule'] = rule
        (m / 'decnet.json').write_text(json.dumps(dict(meta, decoupled_plant=plant)))
        c = controllers.make('decnet_lms', ControllerConfig(model_dir=str(m),
                                                            allow_model_mismatch=True),
                             freefield)
        assert c.band == want, rule


def test_adaptation_band_edges():
    """The band's edges: where the margin reaches min(0.7, half the best) scanning in
    from either end, an edge filter only where the margin beyond it falls below half of
    that (a dip that stays above is left in: stable, and a filter costs NR)."""
    from anc_core import decoupling
    f = np.arange(0, 1001, 10.0)
    margin = np.where(f < 50, -0.2, 1.0)
    margin[f > 900] = 0.3  # below the threshold 0.5, above its half: no low-pass
    assert decoupling.adaptation_band(f, margin, 2000) == (50.0, 1000.0)
    margin[f > 950] = 0.2  # below the half, beyond 950 Hz: the edge at the crossing
    assert decoupling.adaptation_band(f, margin, 2000) == (50.0, 900.0)
    assert decoupling.adaptation_band(f, np.ones_like(f), 2000) == (0.0, 1000.0)
    # best 0.5: threshold 0.25, half 0.125; -0.1 below 50 Hz, 0.1 beyond 950 Hz
    assert decoupling.adaptation_band(f, 0.5 * margin, 2000) == (50.0, 900.0)
    shallow = np.where(f < 50, 0.3, 1.0)  # a dip to 0.3 at the low end: no high-pass
    assert decoupling.adaptation_band(f, shallow, 2000) == (0.0, 1000.0)
    # only the Nyquist bin falls (to 0): the edge is the last bin that holds
    assert decoupling.adaptation_band(f, np.where(f < 1000, 1.0, 0.0), 2000) == (0.0, 990.0)
    with pytest.raises(ValueError, match='no frequency with a positive'):
        decoupling.adaptation_band(f, -np.ones_like(f), 2000)
    with pytest.raises(ValueError, match='LO-HI'):
        decoupling.parse_band('300-100', 2000)


@pytest.mark.parametrize('frame', [1, 5])
def test_band_limited_decnet_lms_fused_equals_frame_loop(ff_model, freefield, frame):
    _, _, d = ff_model
    sig = plant.make_signals(freefield, 'white', 3000, seed=5)
    cfg = ControllerConfig(L=32, mu=0.05, normalized=True, model_dir=str(d),
                           adapt_band='100-600')
    a = engine.run(freefield, 'decnet_lms', sig, cfg, frame_size=frame, fused=True)
    b = engine.run(freefield, 'decnet_lms', sig, cfg, frame_size=frame, fused=False)
    np.testing.assert_array_equal(a.e, b.e)
    # the drive is band-limited: little energy below 50 Hz and above 800 Hz
    from scipy import signal
    fr, p = signal.welch(a.u, fs=freefield.fs, nperseg=256, axis=-1)
    inb = (fr > 150) & (fr < 500)
    assert p[:, fr < 40].mean() < 0.05 * p[:, inb].mean()
    assert p[:, fr > 900].mean() < 0.05 * p[:, inb].mean()


def test_band_limited_update_does_not_drift_where_the_plain_one_does():
    """The decoupled LMS of Eq. (18) on room-far (the 64-tap inverse filters as the
    decoupler: the same update as decnet_lms, seconds of wall time): at a large normalized
    step the plain update drifts to worse than no control within 300 s; adapting in the
    band where the decoupled plant has a margin holds its level."""
    ps = pathsets.builtin('room-far')
    sig = plant.make_signals(ps, 'white', 300 * ps.fs, seed=3)
    out = {}
    for band in ('off', 'auto'):
        cfg = ControllerConfig(mu=0.16, normalized=True, adapt_band=band)
        r = engine.run(ps, 'inverse_fxlms', sig, cfg, frame_size=32)
        t, v = metrics.emse_linear(r.e, r.eta, ps.fs, 1.0)
        out[band] = [10 * np.log10(v[(t >= a) & (t < b)].mean()) for a, b in
                     ((20, 40), (280, 300))]
        off_db = 10 * np.log10(np.mean(r.d[:, -20 * ps.fs:] ** 2))
    assert out['off'][1] > off_db, out  # drifted past no control
    assert out['auto'][1] < out['auto'][0] + 1.0, out  # holds within 1 dB
    assert out['auto'][1] < off_db - 10, out


def test_robust_decnet_loads_for_each_of_its_sets_and_refuses_another(tmp_path, freefield):
    """A DecNet trained over several sets records every set's hash: it loads for each
    without an override and is refused for a set it was not trained on."""
    a = pathsets.builtin('freefield', seed=1)
    b = pathsets.builtin('freefield', seed=2)
    held_out = pathsets.builtin('freefield', seed=3)
    cfg = train.default_config(freefield, D=16, H=32,
                               tau=min(train.default_tau(o) for o in (freefield, a, b)))
    model, info = train.train(freefield, cfg, SMALL, progress=False, also=(a, b))
    d = train.save(model, info, freefield, tmp_path / 'robust', also=(a, b))
    meta = json.loads((d / 'decnet.json').read_text())
    assert [t['sha256'] for t in meta['trained_on']] == [o.digest() for o in (freefield, a, b)]
    for o in (freefield, a, b):
        checkpoint.load(d, o)
    with pytest.raises(checkpoint.CheckpointError, match='2 more'):
        checkpoint.load(d, held_out)
    checkpoint.load(d, held_out, allow_mismatch=True)
    # over its sets the robust DecNet's worst direct residual beats the nominal one's
    nominal = train.train(freefield, cfg, SMALL, progress=False)[0]
    nd = train.save(nominal, {}, freefield, tmp_path / 'nominal')
    net = checkpoint.load(nd, freefield)
    worst = {'robust': max(max(t['decoupling_db']['direct_residual_db'])
                           for t in meta['trained_on']),
             'nominal': max(max(decoupling_report(net, o)['direct_residual_db'])
                            for o in (freefield, a, b))}
    assert worst['robust'] < worst['nominal'] - 1.0, worst


def test_joint_least_squares_inverse_of_one_set_is_its_own(freefield):
    G1 = inverse.ls_inverse(freefield.secondary, 16, 4)
    G2 = inverse.ls_inverse([freefield.secondary, freefield.secondary], 16, 4)
    np.testing.assert_allclose(G1, G2, atol=1e-10)


@pytest.mark.parametrize('edit, message', [
    (lambda m: m['config'].update(scale=float('nan')), 'scale must be a finite'),
    (lambda m: m['config'].update(fs=48000), 'fs 48000'),
    (lambda m: m['config'].update(tau=-3), 'tau must be an integer in'),
    (lambda m: m['config'].update(tau=40), 'below the primary'),
    (lambda m: m.update(tensors_sha256='0' * 64), 'do not match the SHA-256'),
])
def test_checkpoint_is_verified(ff_model, freefield, tmp_path, edit, message):
    import shutil
    _, _, d = ff_model
    bad = tmp_path / 'bad'
    shutil.copytree(d, bad)
    meta = json.loads((bad / 'decnet.json').read_text())
    edit(meta)
    (bad / 'decnet.json').write_text(json.dumps(meta))
    with pytest.raises(checkpoint.CheckpointError, match=message):
        checkpoint.load(bad, freefield)


def test_flipped_weight_bits_are_refused(ff_model, freefield, tmp_path):
    import shutil
    _, _, d = ff_model
    bad = tmp_path / 'flipped'
    shutil.copytree(d, bad)
    w = bytearray((bad / 'decnet.safetensors').read_bytes())
    w[-100] ^= 0x10  # inside the last tensor's data
    (bad / 'decnet.safetensors').write_bytes(bytes(w))
    with pytest.raises(checkpoint.CheckpointError, match='SHA-256'):
        checkpoint.load(bad, freefield)


def test_an_unhashed_cached_model_is_adopted_and_others_only_warned(ff_model, freefield,
                                                                    tmp_path, capsys):
    import shutil

    from anc_core.cache import cache_dir
    _, _, d = ff_model
    for where in (cache_dir() / 'decnet-unhashed-test', tmp_path / 'elsewhere'):
        shutil.rmtree(where, ignore_errors=True)
        shutil.copytree(d, where)
        meta = json.loads((where / 'decnet.json').read_text())
        meta.pop('tensors_sha256')
        (where / 'decnet.json').write_text(json.dumps(meta))
        checkpoint.load(where, freefield)
        assert 'not verified' in capsys.readouterr().err
        now = json.loads((where / 'decnet.json').read_text())
        assert ('tensors_sha256' in now) == (where.parent == cache_dir())
    shutil.rmtree(cache_dir() / 'decnet-unhashed-test')


def test_band_filter_is_scipys_butterworth_and_streams():
    from scipy import signal

    from anc_core import decoupling
    for kind, fc in (('highpass', 54.6875), ('lowpass', 945.0), ('highpass', 3.0)):
        ref = signal.butter(2, fc, kind, fs=2000, output='sos')
        np.testing.assert_allclose(decoupling.butter2(kind, fc, 2000), ref, rtol=1e-9,
                                   atol=1e-12)
    f = decoupling.BandFilter((60.0, 900.0), 2000, 2)
    x = np.random.default_rng(1).standard_normal((2, 3000))
    y = np.hstack([f(x[:, a:a + 7]) for a in range(0, 3000, 7)])  # any framing
    np.testing.assert_allclose(y, signal.sosfilt(f.sos, x, axis=-1), rtol=0, atol=1e-12)
