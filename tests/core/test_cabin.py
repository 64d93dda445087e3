"""The car cabin at K = 4 and 8 and R = 2: the Wiener bound with two references, and every
controller through the runtime the controller node runs."""

import numpy as np
import pytest

from anc_core import controllers, engine, paths, pathsets, plant
from anc_core.controllers import ControllerConfig
from anc_core.deep_manc import train as dm_train


def _nr_db(d, e, skip):
    return 10 * np.log10(np.mean(d[:, skip:] ** 2, axis=1) / np.mean(e[:, skip:] ** 2, axis=1))


@pytest.fixture(scope='module')
def r2():
    return pathsets.builtin('cabin8-r2')


def test_two_reference_wiener_bound_is_what_its_controller_achieves(r2):
    """The bound's predicted error power per mic is the error power the fixed optimal
    controller leaves in the closed loop (no background noise), with two references."""
    L = 32
    sig = plant.make_signals(r2, 'white', 12_000, 3, eta_db=-np.inf)
    res = engine.run(r2, 'wiener', sig, ControllerConfig(L=L), frame_size=32)
    sol = controllers.wiener_solution(r2, controllers.autocorr(sig.x, L + r2.Lp + r2.Ls), L)
    assert sol.W.shape == (8, 2, L)
    skip = L + r2.Lp + r2.Ls
    measured = _nr_db(res.d, res.e, skip)
    np.testing.assert_allclose(measured, sol.nr_db, atol=0.3)
    assert np.all(sol.nr_db > 3)


def test_a_reference_that_reaches_no_mic_leaves_the_one_reference_bound(r2):
    """With the road reference's primary paths zero (it is independent of the engine's),
    the two-reference bound is the engine-only bound, and its weights on the road are 0."""
    L = 24
    one = paths.PathSet(r2.primary[:, :1], r2.secondary, r2.fs)
    two = paths.PathSet(np.concatenate([r2.primary[:, :1], 0 * r2.primary[:, 1:]], axis=1),
                        r2.secondary, r2.fs)
    x = np.random.default_rng(0).standard_normal((2, 40_000))
    M = L + r2.Lp + r2.Ls
    s1 = controllers.wiener_solution(one, controllers.autocorr(x[:1], M), L)
    s2 = controllers.wiener_solution(two, controllers.autocorr(x, M), L)
    # The sample cross-correlation of the two references is not exactly 0: near, not equal.
    np.testing.assert_allclose(s2.nr_db, s1.nr_db, atol=0.1)
    assert np.max(np.abs(s2.W[:, 1])) < 0.1 * np.max(np.abs(s2.W[:, 0]))


def test_correlated_references_are_handled(r2):
    """The second reference a filtered copy of the first plus noise (engine and road from
    one speed: their cross-correlation is not symmetric in the lag): the bound still
    equals the closed loop's error, mic by mic."""
    from scipy import signal

    L = 24
    rng = np.random.default_rng(1)
    n = 12_000
    x1 = rng.standard_normal(n)
    x2 = 0.8 * signal.lfilter([0.0, 0.5, 0.3, -0.2], 1, x1) + 0.6 * rng.standard_normal(n)
    x = np.stack([x1, x2])
    d = np.stack([sum(signal.lfilter(r2.primary[k, r], 1, x[r]) for r in range(2))
                  for k in range(r2.K)])
    sig = plant.Signals(x=x, d=d, eta=np.zeros_like(d))
    res = engine.run(r2, 'wiener', sig, ControllerConfig(L=L), frame_size=32)
    M = L + r2.Lp + r2.Ls
    sol = controllers.wiener_solution(r2, controllers.autocorr(x, M), L)
    np.testing.assert_allclose(_nr_db(res.d, res.e, M), sol.nr_db, atol=0.3)
    # The references swapped (paths and signals alike): the same bound.
    sw = paths.PathSet(r2.primary[:, ::-1], r2.secondary, r2.fs)
    sol_sw = controllers.wiener_solution(sw, controllers.autocorr(x[::-1], M), L)
    np.testing.assert_allclose(sol_sw.nr_db, sol.nr_db, atol=1e-6)


@pytest.fixture(scope='module')
def tiny_deep_manc(tmp_path_factory, r2):
    cfg = dm_train.default_config(r2, C=8, dilations=(1, 2, 4), H=8, groups=2,
                                  lstm_layers=1)
    tc = dm_train.TrainConfig(epochs=1, steps_per_epoch=2, batch=2, T=128, ctx=64,
                              train_seconds=4.0, val_seconds=2.0, val_batch=2)
    model, info = dm_train.train(r2, cfg, tc, noise_kind='white', progress=False)
    return str(dm_train.save(model, info, r2, tmp_path_factory.mktemp('r2_dm')))


@pytest.mark.parametrize('alg', ['off', 'dc_fxlms', 'c_fxlms', 'inverse_fxlms',
                                 'decnet_lms', 'deep_manc', 'wiener'])
def test_every_controller_runs_eight_channels_and_two_references(alg, r2, tiny_deep_manc):
    """Frames of 8 channels and 2 references through the controller runtime (clip, guard
    and all) on cabin8-r2: finite drives of the right shape; the adaptive ones and the
    bound reduce the noise at every seat, none diverges."""
    cfg = ControllerConfig(L=48, model_dir=tiny_deep_manc if alg == 'deep_manc' else None)
    n = 16_000
    sig = plant.make_signals(r2, 'white', n, 0)
    res, rt = engine.run_guarded(r2, alg, sig, cfg, frame_size=32)
    assert res.u.shape == (8, n) and res.x.shape == (2, n)
    assert np.all(np.isfinite(res.e))
    nr = _nr_db(res.d, res.e, 3 * n // 4)
    first = _nr_db(res.d[:, :n // 2], res.e[:, :n // 2], n // 4)
    if alg == 'off':
        np.testing.assert_allclose(nr, 0, atol=0.2)
    elif alg != 'deep_manc':  # (a one-epoch network: only its shape and finiteness)
        assert np.all(nr > 5), nr
        if alg != 'wiener':
            assert np.all(nr >= first - 1.0), (first, nr)  # still converging, not diverging


def test_cabin_experiment_writes_its_table_and_figure_and_judges_the_claim(tmp_path):
    from anc_core.experiments import cabin

    s = cabin.run(tmp_path, seconds=4.0, sets=('cabin4',), noises=('white',),
                  methods=('dc_fxlms', 'c_fxlms', 'decnet_lms'), workers=1, progress=False)
    for f in ('cabin_summary.json', 'cabin_table.md', 'cabin.png'):
        assert (tmp_path / f).is_file()
    case = s['cases']['cabin4/white']
    assert case['seats'] == ['front left', 'front right', 'rear left', 'rear right']
    m = case['methods']
    assert set(m) == {'off', 'wiener', 'dc_fxlms', 'c_fxlms', 'decnet_lms'}
    # The bound is a bound: no controller's steady EMSE is below it (by more than the
    # spread of a 0.4-s window), and uncontrolled is far above it.
    for alg, v in m.items():
        assert min(v['above_wiener_db']) > -1.0, (alg, v['above_wiener_db'])
    assert min(m['off']['above_wiener_db']) > 30
    assert all(abs(v) < 0.2 for v in m['off']['nr_seat_db'].values())
    assert min(m['c_fxlms']['nr_seat_db'].values()) > 10
    claim = case['claim_decoupling_beats_decentralized']
    assert claim['holds'] == (m['decnet_lms']['emse_steady_db'] < m['dc_fxlms']['emse_steady_db'])
    assert case['best_adaptive'] in ('dc_fxlms', 'c_fxlms', 'decnet_lms')
    assert '| c_fxlms |' in (tmp_path / 'cabin_table.md').read_text()


def test_the_inverse_regularization_is_the_one_that_decouples_best_and_the_cabin_converges():
    """The inverse FxLMS's default regularization is the one of inverse.BETAS whose inverse
    decouples the model best. Its crosstalk (from the FIR taps) is what the decoupled
    plant measured with white inputs shows (decoupling.decoupled_plant); on `cabin8` it
    is not the lightest one, and there the default converges on car noise at every mic,
    where the lightest diverges."""
    from anc_core import decoupling, inverse, metrics
    from anc_core.controllers.decoupled import FIRDecoupler

    ps = pathsets.resolve('cabin8')
    tau = max(int(ps.direct_delays()['primary'].min()) - 1, 0)
    beta, H, got = inverse.auto_beta(ps.secondary, 64, tau)
    assert got[beta] == min(got.values()) and beta > min(inverse.BETAS)
    for b in (min(inverse.BETAS), beta):
        h = inverse.freq_inverse(ps.secondary, 64, tau, beta=b)
        rep = decoupling.decoupled_plant(FIRDecoupler(h, tau), ps)
        assert abs(rep['crosstalk_db'].max() - got[b]) < 1.5, (b, rep['crosstalk_db'].max())
    ctrl = controllers.make('inverse_fxlms', ControllerConfig(), ps)
    assert ctrl.inverse_beta == beta
    sig = plant.make_signals(ps, 'car', int(30 * ps.fs), 0)
    nr = {}
    for b in (None, min(inverse.BETAS)):
        with np.errstate(all='ignore'):
            res = engine.run(ps, 'inverse_fxlms', sig, ControllerConfig(inverse_beta=b),
                             frame_size=32)
        nr[b] = metrics.nr_db(res.d, res.e, 0.1)
    assert np.all(nr[None] > 15), nr[None]
    assert not np.all(np.nan_to_num(nr[min(inverse.BETAS)], nan=-99) > 15)
