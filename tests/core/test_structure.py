"""The structure bound of a decoupled controller, the crosstalk-only decoupler and the
updates through the measured decoupled plant G."""

import numpy as np
import pytest

from anc_core import engine, paths, pathsets, plant, structure
from anc_core.controllers import ControllerConfig, ControllerError, autocorr
from anc_core.inverse import ls_inverse


@pytest.fixture(scope='module')
def sig_room(room):
    return plant.make_signals(room, 'white', 2000 * 8, seed=5)


def test_identity_decoupler_gives_the_wiener_bound(room, sig_room):
    rxx = autocorr(sig_room.x, 64 + room.Lp + room.Ls)
    eye = np.zeros((room.K, room.K, 1))
    eye[np.arange(room.K), np.arange(room.K), 0] = 1.0
    G = structure.decoupled_fir(room.secondary, eye)
    np.testing.assert_allclose(G, room.secondary)
    a = structure.wiener_bound(room, rxx, 64)
    b = structure.structure_bound(room, G, rxx, 64)
    np.testing.assert_allclose(a.nr_db, b.nr_db, atol=1e-9)


def test_structure_bound_matches_a_least_squares_solve_on_the_signals():
    # a small set: K = 2, short paths; the optimal filters of L taps through G fitted to the
    # simulated signals by least squares give the bound's error power
    ps = pathsets.builtin('freefield')
    rng = np.random.default_rng(3)
    S = ps.secondary + 0.3 * rng.standard_normal(ps.secondary.shape) * np.max(
        np.abs(ps.secondary))
    ps = paths.PathSet(ps.primary, S, ps.fs, dict(ps.meta, name='perturbed'))
    L, n = 16, 40000
    x = rng.standard_normal((1, n))
    d = plant.StreamingFIR(ps.primary)(x)
    H = ls_inverse(S, 8, 2)
    G = structure.decoupled_fir(S, H)
    bound = structure.structure_bound(ps, G, autocorr(x, L + ps.Lp + G.shape[2]), L)
    # regressors: G_kj * x delayed 0 .. L-1, for every filter j
    K = ps.K
    cols = []
    for j in range(K):
        gx = [np.convolve(x[0], G[k, j])[:n] for k in range(K)]
        for m in range(L):
            cols.append(np.stack([np.r_[np.zeros(m), g[:n - m]] for g in gx]))
    A = np.stack(cols, axis=-1)  # (K, n, K L)
    w = np.linalg.lstsq(A.reshape(K * n, -1), -d.reshape(-1), rcond=None)[0]
    e = d + A @ w
    got = 10 * np.log10(np.sum(d ** 2) / np.sum(e ** 2))
    assert got == pytest.approx(bound.nr_db_total, abs=0.3)


def test_crosstalk_decoupler_keeps_each_direct_path(room):
    H = ls_inverse(room.secondary, 32, 0, 'crosstalk')
    G = structure.decoupled_fir(room.secondary, H)
    Ls = room.Ls
    for k in range(room.K):
        direct = G[k, k, :Ls] - room.secondary[k, k]
        assert np.sum(direct ** 2) < 0.05 * np.sum(room.secondary[k, k] ** 2)
        for j in range(room.K):
            if j != k:
                assert np.sum(G[k, j] ** 2) < 0.05 * np.sum(room.secondary[k, j] ** 2)
    with pytest.raises(ValueError, match='target'):
        ls_inverse(room.secondary, 32, 0, 'nope')


def test_the_delay_target_caps_the_cabin_and_the_crosstalk_one_does_not():
    c = structure.choose_target(pathsets.builtin('cabin4'))
    by = {(t, tau): v for t, tau, v in c['candidates']}
    assert by['delay', c['candidates'][0][1]] < c['wiener_db'] - 10
    assert c['target'] == 'crosstalk' and c['structure_db'] > c['wiener_db'] - 3.5


def _tail_nr(res):
    n = res.e.shape[1]
    t = slice(n - n // 10, None)
    return float(10 * np.log10(np.sum(res.d[:, t] ** 2) / np.sum(res.e[:, t] ** 2)))


@pytest.mark.parametrize('alg', ['decnet_lms', 'inverse_fxlms'])
def test_update_through_g_reaches_the_structure_bound(room, alg):
    # no background noise (the bound has none); 60 s: past the default step's convergence
    sig = plant.make_signals(room, 'white', 2000 * 60, seed=8, eta_db=-np.inf)
    cfg = ControllerConfig(decnet_target='crosstalk', decnet_update='decoupled')
    res = engine.run(room, alg, sig, cfg, frame_size=32)
    ctrl = engine.make_controller(alg, room, cfg, sig.x)
    b = structure.bounds(room, ctrl.decoupler, sig.x, 160)
    assert _tail_nr(res) > b['structure_db_total'] - 1.0, (alg, _tail_nr(res), b)
    # the paper's form on the same decoupler target is refused with the reason
    with pytest.raises(ControllerError, match='decoupled or diagonal'):
        ControllerConfig(decnet_target='crosstalk', decnet_update='delay')


@pytest.mark.parametrize('update', ['decoupled', 'diagonal'])
@pytest.mark.parametrize('frame', [1, 32])
def test_g_forms_fused_equal_frame_loop(room, sig_room, update, frame):
    cfg = ControllerConfig(decnet_target='crosstalk', decnet_update=update)
    runs = [engine.run(room, 'decnet_lms', sig_room, cfg, frame_size=frame, fused=f)
            for f in (True, False)]
    np.testing.assert_array_equal(runs[0].e, runs[1].e)


def test_bad_target_and_update_refused():
    with pytest.raises(ControllerError, match='decnet_target'):
        ControllerConfig(decnet_target='inverse')
    with pytest.raises(ControllerError, match='decnet_update'):
        ControllerConfig(decnet_update='fast')


@pytest.mark.parametrize('update', ['decoupled', 'diagonal'])
@pytest.mark.parametrize('frame', [1, 32])
def test_g_forms_match_the_numpy_loop(room, update, frame):
    from anc_core import reference

    n = 3000
    sig = plant.make_signals(room, 'white', n, seed=12)
    cfg = ControllerConfig(L=64, mu=2e-3, leakage=0.0, decnet_target='crosstalk',
                           decnet_update=update, inverse_length=16)
    res = engine.run(room, 'inverse_fxlms', sig, cfg, frame_size=frame)
    ctrl = engine.make_controller('inverse_fxlms', room, cfg, sig.x)
    e, u = reference.decoupled_fxlms_numpy(room.primary, room.secondary, ctrl.decoupler.h,
                                           ctrl.G, sig.x, sig.eta, 64, 2e-3,
                                           decentralized=update == 'diagonal', frame=frame)
    assert np.mean(e[:, -1000:] ** 2) < 0.8 * np.mean(res.d[:, -1000:] ** 2)
    assert np.max(np.abs(res.e - e)) < 1e-9 * np.max(np.abs(e))
    assert np.max(np.abs(res.u - u)) < 1e-9 * np.max(np.abs(u))


def test_with_an_exact_decoupler_the_forms_give_the_same_weights(room):
    # no crosstalk: S = 0.8 z^-1 I, so a decoupler to a delay is exact (H = z^-(tau-1) / 0.8)
    # and G = z^-tau I: Eq. (18) and the update through G are the same algorithm
    S = np.zeros((2, 2, 8))
    S[0, 0, 1] = S[1, 1, 1] = 0.8
    ps = paths.PathSet(room.primary, S, room.fs, dict(room.meta, name='diagonal'))
    sig = plant.make_signals(ps, 'white', 6000, seed=2)
    w = {}
    for update in ('delay', 'diagonal'):
        cfg = ControllerConfig(L=32, mu=0.05, normalized=True, leakage=0.0,
                               decnet_target='delay', decnet_update=update,
                               inverse_length=16, inverse_beta=1e-9, tau=4)
        ctrl = engine.make_controller('inverse_fxlms', ps, cfg, sig.x)
        engine.run(ps, 'inverse_fxlms', sig, cfg, frame_size=32, controller=ctrl)
        w[update] = ctrl.W.copy()
    assert np.any(w['delay'])
    np.testing.assert_allclose(w['diagonal'], w['delay'], rtol=1e-5,
                               atol=1e-7 * np.max(np.abs(w['delay'])))


def test_g_is_stored_with_the_checkpoint_and_is_what_the_network_does(room, sig_room):
    ctrl = engine.make_controller('decnet_lms', room, None, sig_room.x)
    assert ctrl.update == 'decoupled' and ctrl.target == 'equalize'
    stored = np.asarray(ctrl.decoupler.meta['decoupled_fir'])
    np.testing.assert_array_equal(ctrl.G, stored)
    again = structure.decoupled_fir(room.secondary,
                                    structure.decoupler_fir(ctrl.decoupler, room.K))
    np.testing.assert_allclose(again, stored, atol=1e-6 * np.max(np.abs(stored)))


def test_allpass_part_is_all_pass_and_leaves_a_minimum_phase_rest(room):
    from anc_core.inverse import ALLPASS_NFFT, allpass_part

    h = room.secondary[0, 0]
    a = allpass_part(h, ALLPASS_NFFT)
    A = np.abs(np.fft.fft(a, ALLPASS_NFFT))
    np.testing.assert_allclose(A, 1.0, atol=1e-6)
    # a minimum-phase FIR is its own minimum-phase part: its all-pass part is the identity
    mp = np.array([1.0, 0.5, 0.2])
    np.testing.assert_allclose(allpass_part(mp, 3), [1.0, 0.0, 0.0], atol=1e-9)
    # a pure delay stays a delay
    d = np.zeros(8)
    d[3] = 1.0
    np.testing.assert_allclose(allpass_part(d), d, atol=1e-9)


def test_allpass_target_converges_fast_on_the_cabin():
    # the all-pass decoupler leaves each filter a plant that is almost a delay: on cabin4
    # within 3 dB of its end within 20 s, where c_fxlms takes about a minute
    ps = pathsets.builtin('cabin4')
    sig = plant.make_signals(ps, 'white', ps.fs * 60, seed=3)
    cfg = ControllerConfig(decnet_target='allpass', decnet_update='decoupled')
    res = engine.run(ps, 'inverse_fxlms', sig, dataclass_replace(cfg, inverse_length=32),
                     frame_size=32)
    ref = engine.run(ps, 'c_fxlms', sig, frame_size=32)
    fs = ps.fs

    def nr_at(r, a, b):
        return float(10 * np.log10(np.sum(r.d[:, a * fs:b * fs] ** 2)
                                   / np.sum(r.e[:, a * fs:b * fs] ** 2)))

    end = nr_at(res, 50, 60)
    assert nr_at(res, 15, 20) > end - 3.0
    assert nr_at(ref, 15, 20) < nr_at(ref, 50, 60) - 3.0  # c_fxlms is not there yet
    assert end > 30.0


def dataclass_replace(cfg, **kw):
    import dataclasses
    return dataclasses.replace(cfg, **kw)


def test_equalized_part_is_flat_above_its_floor_and_keeps_deeper_notches(room):
    from anc_core.inverse import ALLPASS_NFFT, allpass_part, equalized_part

    for h in (room.secondary[0, 0], 37.0 * room.secondary[1, 0]):  # scale-free
        t = equalized_part(h, ALLPASS_NFFT)
        H = np.abs(np.fft.fft(h, ALLPASS_NFFT))
        T = np.abs(np.fft.fft(t, ALLPASS_NFFT))
        floor = 10 ** (-10 / 20) * np.sqrt(np.mean(H ** 2))
        above = H >= floor
        # flat where the path is within 10 dB of its RMS, H / floor in its deeper notches
        np.testing.assert_allclose(T[above], T[above].mean(), rtol=1e-3)
        np.testing.assert_allclose(T[~above] / T[above].mean(), H[~above] / floor, rtol=1e-3)
        assert np.sum(t ** 2) == pytest.approx(np.sum(h ** 2), rel=1e-9)
        # causal: the first taps where h has none (its onset) stay empty
        onset = int(np.argmax(np.abs(h) > 1e-6 * np.max(np.abs(h))))
        assert np.max(np.abs(t[:onset]), initial=0.0) < 1e-6 * np.max(np.abs(t))
    h = room.secondary[0, 0]
    np.testing.assert_allclose(equalized_part(h, floor_db=np.inf), h)
    a = allpass_part(h)
    np.testing.assert_allclose(equalized_part(h, floor_db=-np.inf),
                               a * np.linalg.norm(h) / np.linalg.norm(a), atol=1e-12)


def _nr_between(r, fs, a, b):
    return float(10 * np.log10(np.sum(r.d[:, a * fs:b * fs] ** 2)
                               / np.sum(r.e[:, a * fs:b * fs] ** 2)))


def test_equalize_target_converges_fast_and_ends_near_c_fxlms_on_the_cabin():
    # The crosstalk-only decoupler keeps every notch of s_kk in its filters' plant and is
    # still climbing after a minute; the equalizing one flattens them down to -10 dB: within
    # 3 dB of its end within 20 s, ahead of c_fxlms and of the crosstalk-only one there,
    # and within 1.5 dB of c_fxlms at the end of a 60-s run (c_fxlms still converging)
    ps = pathsets.builtin('cabin4')
    fs = ps.fs
    sig = plant.make_signals(ps, 'white', fs * 60, seed=3)
    runs = {t: engine.run(ps, 'inverse_fxlms', sig, ControllerConfig(
        decnet_target=t, decnet_update='decoupled', inverse_length=32), frame_size=32)
        for t in ('equalize', 'crosstalk')}
    ref = engine.run(ps, 'c_fxlms', sig, frame_size=32)
    eq, ct = runs['equalize'], runs['crosstalk']
    end = _nr_between(eq, fs, 50, 60)
    assert _nr_between(eq, fs, 15, 20) > end - 3.0
    assert _nr_between(eq, fs, 15, 20) > _nr_between(ref, fs, 15, 20) + 3.0
    assert _nr_between(eq, fs, 15, 20) > _nr_between(ct, fs, 15, 20) + 3.0
    assert end > _nr_between(ref, fs, 50, 60) - 1.5
    assert end > _nr_between(ct, fs, 50, 60)


def test_equalize_delay_is_the_one_of_highest_bound_and_below_the_primary_delay():
    for name in ('cabin4', 'room'):
        ps = pathsets.builtin(name)
        c = structure.target_tau(ps, 'equalize')
        pd = int(ps.direct_delays()['primary'].min())
        taus = [t for t, _ in c['candidates']]
        assert max(taus) < pd and c['tau'] in taus
        best = max(v for _, v in c['candidates'])
        assert c['structure_db'] >= best - structure.TIE_DB
        # within 3.5 dB of the Wiener bound (white reference)
        assert c['structure_db'] > structure.choose_target(ps)['wiener_db'] - 3.5
    with pytest.raises(ValueError, match='crosstalk, allpass or equalize'):
        structure.target_tau(pathsets.builtin('room'), 'delay')


def test_the_paper_update_drifts_to_the_fixed_point_the_structure_predicts(room):
    # A least-squares decoupler of `room` to a delay leaves a crosstalk and direct-path
    # residual: G = S * H is not z^-tau I. Eq. (18) (no leakage, full band) first passes
    # near the structure bound, then drifts to its own fixed point, which
    # delay_update_fixed_point predicts from G alone (no LMS run); the update through G on
    # the same decoupler reaches the structure bound instead
    from anc_core.controllers.decoupled import FIRDecoupler

    sig = plant.make_signals(room, 'white', 2000 * 150, seed=4, eta_db=-np.inf)
    cfg = ControllerConfig(decnet_target='delay', decnet_update='delay', mu=0.2,
                           normalized=True, leakage=0.0, adapt_band='off')
    ctrl = engine.make_controller('inverse_fxlms', room, cfg, sig.x)
    H = ls_inverse(room.secondary, 32, ctrl.tau, 'delay')
    ctrl.decoupler = FIRDecoupler(H, ctrl.tau)
    ctrl.reset(32)
    G = structure.decoupled_fir(room.secondary, H)
    fp = structure.delay_update_fixed_point(room, G, ctrl.tau, 160)
    assert fp['stable']
    res = engine.run(room, 'inverse_fxlms', sig, cfg, frame_size=32, controller=ctrl)
    n = res.e.shape[1]
    tail = slice(n - n // 10, None)
    nr = 10 * np.log10(np.sum(res.d[:, tail] ** 2, axis=1) / np.sum(res.e[:, tail] ** 2, axis=1))
    np.testing.assert_allclose(nr, fp['nr_db'], atol=1.0)
    assert np.linalg.norm(ctrl.W - fp['W']) < 0.15 * np.linalg.norm(fp['W'])
    rxx = autocorr(sig.x, 160 + room.Lp + G.shape[2])
    bound = structure.structure_bound(room, G, rxx, 160).nr_db_total
    assert fp['nr_db_total'] < bound - 6.0  # the fixed point is far below the structure's


def test_anc_train_decnet_takes_the_target_and_its_delay(tmp_path, capsys):
    import json

    from anc_core import cli

    out = tmp_path / 'eq'
    assert cli.main(['train', 'decnet', '--paths', 'freefield', '--out', str(out),
                     '--epochs', '1', '--D', '8', '--H', '8', '--target', 'equalize']) == 0
    meta = json.loads((out / 'decnet.json').read_text())
    ps = pathsets.builtin('freefield')
    assert meta['config']['target'] == 'equalize'
    assert meta['config']['tau'] == structure.target_tau(ps, 'equalize', D=8)['tau']
    assert np.asarray(meta['decoupled_fir']).shape[:2] == (ps.K, ps.K)
    assert 'target equalize' in capsys.readouterr().out


def test_decoupling_report_measures_against_the_decoupler_target(room):
    # a crosstalk-only decoupler leaves each mic its own direct path: measured against that
    # target its residual is small, against the paper's z^-tau it is the whole path
    from anc_core.controllers.decoupled import FIRDecoupler
    from anc_core.decnet.report import decoupling_report

    dec = FIRDecoupler(ls_inverse(room.secondary, 32, 0, 'crosstalk'), 0)
    own = decoupling_report(dec, room, target='crosstalk')
    paper = decoupling_report(dec, room, target='delay')
    assert own['target'] == 'crosstalk' and max(own['direct_residual_db']) < -15.0
    assert min(paper['direct_residual_db']) > max(own['direct_residual_db']) + 10.0


def test_a_decoupler_to_a_delay_is_refused_where_the_direct_path_starts_at_tau(room):
    # a frame of 8 samples of loop latency puts room's direct paths at tau (8): the inverse
    # to that delay left Eq. (18) unstable (it diverged, the guard backing off); refused
    # with the reason, while decnet_lms's default (it keeps each direct path) still builds
    from anc_core.controllers.decoupled import FIRDecoupler  # noqa: F401  (the module)

    late = room.delayed(8)
    with pytest.raises(ControllerError, match='not less than tau'):
        engine.make_controller('inverse_fxlms', late, ControllerConfig(),
                               plant.make_signals(late, 'white', 4000, 0).x)
    ok = engine.make_controller('inverse_fxlms', room.delayed(6), ControllerConfig(),
                                plant.make_signals(room, 'white', 4000, 0).x)
    assert ok.tau == 8


def test_the_delay_choice_is_kept_on_disk_and_a_corrupt_entry_is_recomputed(tmp_path,
                                                                           monkeypatch):
    # a build asks for it each time (1-2.5 s of least squares): computed once per set
    monkeypatch.setenv('ANC_CACHE_DIR', str(tmp_path))
    ps = pathsets.builtin('freefield')
    structure._SHAPED_TAU.clear()
    first = structure.target_tau(ps, 'equalize')
    files = list((tmp_path / 'structure').glob('*.json'))
    assert len(files) == 1
    structure._SHAPED_TAU.clear()
    assert structure.target_tau(ps, 'equalize') == first  # read back
    files[0].write_text('{"tau": ')  # corrupt: computed again, and rewritten
    structure._SHAPED_TAU.clear()
    assert structure.target_tau(ps, 'equalize') == first
    assert structure._stored_choice((ps.digest(), 'equalize', 160, 32)) == first
