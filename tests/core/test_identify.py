"""Secondary-path identification and the self-calibrating controller (no DDS)."""

import numpy as np
import pytest

from anc_core import controllers, engine, host, identify, metrics, paths, pathsets, plant
from anc_core.controllers import ControllerConfig, ControllerError
from anc_core.controllers.decoupled import PAPER_FORM
from anc_core.experiments.selfcal import latency_set, longest_louder_s, recovery_s
from anc_core.identify import IdentifyConfig, IdentifyError, JointLS, SelfCal
from anc_core.paths import PathSet


def _scaled(ps: PathSet, gs: float, gp: float) -> PathSet:
    return PathSet(ps.primary * gp, ps.secondary * gs, ps.fs, dict(ps.meta, name='scaled'))


# -- the estimator ---------------------------------------------------------------------------

@pytest.mark.parametrize('Ls, Lp', [(8, 12), (2, 2), (1, 3)])
def test_joint_ls_recovers_random_paths_exactly_without_noise(Ls, Lp):
    rng = np.random.default_rng(3)
    K, R, n = 2, 2, 4000
    S, P = rng.standard_normal((K, K, Ls)), rng.standard_normal((K, R, Lp))
    x, u = rng.standard_normal((R, n)), rng.standard_normal((K, n))
    e = plant.StreamingFIR(S)(u) + plant.StreamingFIR(P)(x)
    est = JointLS(K, R, Ls, Lp)
    for a in range(0, n, 37):  # frames of any size
        est.update(x[:, a:a + 37], u[:, a:a + 37], e[:, a:a + 37])
    S_hat, P_hat, res = est.solve()
    assert np.all(identify.misalignment_db(S_hat, S) < -100)
    assert np.all(identify.misalignment_db(P_hat, P) < -100)
    assert np.all(res < 1e-6 * np.mean(e ** 2))  # (e'e - theta'C: cancellation)


def test_joint_ls_blocks_equal_one_whole_update():
    rng = np.random.default_rng(4)
    x, u, e = rng.standard_normal((1, 512)), rng.standard_normal((2, 512)), \
        rng.standard_normal((2, 512))
    # (without forgetting: with it, the weights step per block, not per sample)
    a, b = JointLS(2, 1, 16, 24), JointLS(2, 1, 16, 24)
    a.update(x, u, e)
    for i in range(0, 512, 64):
        b.update(x[:, i:i + 64], u[:, i:i + 64], e[:, i:i + 64])
    np.testing.assert_allclose(a.G, b.G, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(a.C, b.C, rtol=1e-10, atol=1e-9)


# -- start-up identification against the truth ----------------------------------------------

@pytest.mark.parametrize('name', ['room', 'room-far'])
@pytest.mark.parametrize('kind', ['white', 'car'])
def test_startup_identification_within_minus_20_db_on_every_path(name, kind):
    ps = pathsets.builtin(name)
    model, ev, mis = identify.identify_offline(ps, kind, 3.0, seed=2)
    assert mis.shape == (ps.K, ps.K)
    assert np.all(mis <= -20.0), mis
    # the bulk delays of the secondary paths come out as they are
    np.testing.assert_array_equal(model.direct_delays()['secondary'],
                                  ps.direct_delays()['secondary'])
    # the model keeps the taps that stand out of the estimation noise: the paths' support
    assert ps.Ls <= model.Ls <= IdentifyConfig().secondary_taps(ps.fs)
    assert model.meta['source'] == 'identified' and ev.snr_db > 10
    # the misalignment the estimate's own covariance predicts (no truth needed) is the
    # measured one
    fit = np.array([float(v) for v in ev.fit_db.split(',')]).reshape(ps.K, ps.K)
    assert np.all(np.abs(fit - mis) < 3.0), (fit, mis)


def test_identification_aims_the_aux_level_whatever_the_gains():
    """Secondary paths 40 dB louder and primary 20 dB quieter than room: the aux noise still
    lands at aux_db below the error at the loudest mic, and the model is as good."""
    base = pathsets.builtin('room')
    for gs, gp in ((1.0, 1.0), (100.0, 0.1)):
        ps = _scaled(base, gs, gp)
        N = 32
        n = int(4.0 * ps.fs) // N * N
        sig = plant.make_signals(ps, 'white', n, seed=1)
        pl, aux_fir = plant.Plant(ps), plant.StreamingFIR(ps.secondary)
        sc = SelfCal(IdentifyConfig(seconds=3.0), ps.fs, ps.K, ps.R, N)
        ratio = []
        for b in range(n // N):
            sl = slice(b * N, (b + 1) * N)
            v = sc.aux(b)
            y = aux_fir(v)
            e = pl.error(v, sig.d[:, sl], sig.eta[:, sl])
            if b * N > 2.0 * ps.fs:  # the level is aimed by then
                ratio.append(np.mean(y ** 2, axis=1) / np.mean(sig.d[:, sl] ** 2, axis=1))
            sc.observe(b, sig.x[:, sl], v, e)
            upd = sc.take_update()
            if upd is not None:
                break
        assert upd is not None
        aux_db = 10 * np.log10(np.max(np.mean(ratio, axis=0)))
        assert -21.5 < aux_db < -18.5, (gs, aux_db)
        assert np.all(identify.misalignment_db(upd.paths.secondary, ps.secondary) < -20)


# -- secondary changes of the plant ----------------------------------------------------------

def test_every_secondary_change_form(room):
    d = plant.parse_secondary_change('delay:3@0.5', room)
    assert d.n0 == 1000 and d.S.shape == (2, 2, room.Ls + 3)
    np.testing.assert_array_equal(d.S[..., 3:], room.secondary)
    assert not np.any(d.S[..., :3])
    g = plant.parse_secondary_change('gain:6@1', room)
    np.testing.assert_allclose(g.S, room.secondary * 10 ** 0.3)
    j = plant.parse_secondary_change('room~12@2.5', room)
    np.testing.assert_array_equal(j.S, pathsets.builtin('room', seed=12).secondary)
    assert j.n0 == 5000 and j.frame(32) == 157
    assert plant.parse_secondary_change('', room) is None
    for bad, word in (('delay:x@1', 'delay'), ('gain:100@1', 'gain'), ('room@', 'time'),
                      ('@1', 'expected'), ('nosuch@1', 'unknown path set'),
                      ('delay:3@-1', '>= 0'), ('room~x@1', 'seed'),
                      ('delay:3', 'expected')):
        with pytest.raises(ValueError, match=word):
            plant.parse_secondary_change(bad, room)


def test_the_plant_plays_the_changed_paths_with_the_drives_history(room):
    """e after the change = d + S2 * u + eta, S2 acting on the drives from before too."""
    from anc_core.session import SessionConfig
    from anc_core.simruntime import SimRuntime

    N, seconds = 32, 1.0
    cfg = SessionConfig.for_paths(room, N, seconds=seconds, secondary_change='delay:5@0.5')
    sim = SimRuntime(cfg, room, keep_signals=True)
    rng = np.random.default_rng(0)
    for b in sim.frames():
        sim.start(b)
        sim.finish(b, rng.standard_normal((2, N)))
    r = sim.recorded()
    S2 = plant.parse_secondary_change('delay:5@0', room).S
    n0 = -(-1000 // N) * N
    y1 = plant.StreamingFIR(room.secondary)(r['u'])
    y2 = plant.StreamingFIR(S2)(r['u'])
    np.testing.assert_allclose(r['e'][:, :n0], (r['d'] + y1 + r['eta'])[:, :n0], atol=1e-12)
    np.testing.assert_allclose(r['e'][:, n0:], (r['d'] + y2 + r['eta'])[:, n0:], atol=1e-12)


# -- the self-calibrating controller ---------------------------------------------------------

def _session(ps, alg, model, change='', seconds=20.0, cfg=None, **kw):
    kw.setdefault('identify_cfg', IdentifyConfig(seconds=3.0))  # short: tests of the schedule
    with np.errstate(all='ignore'):
        return engine.run_guarded(ps, alg, None, cfg, frame_size=32, secondary_model=model,
                                  secondary_change=change, seconds=seconds, seed=0, **kw)


@pytest.mark.parametrize('alg', ['dc_fxlms', 'c_fxlms', 'inverse_fxlms'])
def test_identify_reaches_the_known_s_reduction(room, alg):
    # inverse_fxlms at the default identification (it needs its accuracy); the FxLMS
    # controllers are as good on a 3-s one
    cfg = ControllerConfig()
    seconds = 50.0 if alg == 'inverse_fxlms' else 20.0
    icfg = None if alg == 'inverse_fxlms' else IdentifyConfig(seconds=3.0)
    known, _ = engine.run_guarded(room, alg, None, cfg, frame_size=32, seconds=seconds)
    ident, rt = engine.run_guarded(room, alg, None, cfg, frame_size=32, seconds=seconds,
                                   secondary_model='identify', identify_cfg=icfg)
    tail = slice(int(0.6 * known.d.shape[1]), None)  # identified and converged by then
    nr_k = metrics.nr_db(known.d[:, tail], known.e[:, tail])
    nr_i = metrics.nr_db(ident.d[:, tail], ident.e[:, tail])
    assert np.all(nr_k > 20)  # the known-S run works at all
    assert np.all(nr_i > nr_k - 1.5), (nr_k, nr_i)
    kinds = [e.kind for e in rt.events]
    assert kinds.count('identified') == 1 and 'change_detected' not in kinds
    # every controller that ran was built on the measured model, never on the plant
    assert rt.ctrl.ctx.paths.meta['source'] == 'identified'
    assert rt.ctrl.ctx.paths.digest() != room.digest()


def test_identify_never_gives_the_controller_the_plant(monkeypatch):
    """The controller is built only on what the self-calibration measured."""
    plant_ps = pathsets.resolve('room~12')
    seen = []
    real = engine.make_controller

    def spy(alg, ps, cfg, x=None):
        seen.append(ps)
        return real(alg, ps, cfg, x)

    monkeypatch.setattr(engine, 'make_controller', spy)
    monkeypatch.setattr(controllers, 'make', lambda alg, cfg, ctx: (
        seen.append(ctx.paths), controllers.REGISTRY[alg](cfg, ctx))[1])
    res, rt = _session(plant_ps, 'c_fxlms', 'identify', seconds=8.0)
    assert seen and all(p.digest() != plant_ps.digest() for p in seen)
    assert np.all(metrics.nr_db(res.d, res.e) > 15)


def test_a_stale_model_diverges_and_identify_recovers_on_a_latency():
    """1 ms more on every secondary path: built on the nominal room the controller is held
    muted by the guard; measuring its paths it reaches the known-S reduction."""
    room = pathsets.builtin('room')
    plant_ps = latency_set(room, 1.0)
    stale, rts = _session(plant_ps, 'c_fxlms', room)
    known, _ = _session(plant_ps, 'c_fxlms', 'paths')
    ident, _ = _session(plant_ps, 'c_fxlms', 'identify')
    nr_s, nr_k, nr_i = (metrics.nr_db(r.d, r.e) for r in (stale, known, ident))
    assert rts.stats['guard_trips'] > 0 and np.all(nr_s < 3)
    assert np.all(nr_i > nr_k - 2.0) and np.all(nr_k > 18)


@pytest.mark.parametrize('change', ['delay:4', 'gain:6', 'room~12'])
def test_a_secondary_change_is_detected_and_recovered(room, change):
    at, seconds = 10.0, 40.0
    res, rt = _session(room, 'c_fxlms', 'identify', f'{change}@{at:g}', seconds)
    detected = [e for e in rt.events if e.kind == 'change_detected']
    assert detected and detected[0].frame * 32 / room.fs - at < 0.2
    before = 10 * np.log10(np.sum(res.d[:, 14000:20000] ** 2) /
                           np.sum(res.e[:, 14000:20000] ** 2))
    rec = recovery_s(res.d, res.e, room.fs, at, before - 3.0)
    assert rec is not None and rec <= 20.0, rec
    assert longest_louder_s(res.d + res.eta, res.e, room.fs) <= 1.0
    rebuilt = [e for e in rt.events if e.kind == 'identified' and e.reason == 'change']
    assert rebuilt and rebuilt[0].rebuild
    if change.startswith('delay'):  # the measured model carries the device's latency
        assert rebuilt[0].secondary_delay == 4 + int(room.direct_delays()['secondary'].min())
    mis = [float(v) for v in rebuilt[0].misalignment_db.split(',')]
    assert max(mis) < -20  # against the plant's new paths (the truth, for metrics)
    # measured on while control runs, the model is handed over again, closer to the truth
    refined = [e for e in rt.events if e.kind == 'identified' and e.reason == 'refine']
    assert len(refined) == 1 and refined[0].frame > rebuilt[0].frame
    mis_r = [float(v) for v in refined[0].misalignment_db.split(',')]
    assert max(mis_r) < max(mis) - 3.0


def test_a_swap_keeps_the_identified_model(room):
    cfg = ControllerConfig()
    res, rt = _session(room, 'c_fxlms', 'identify', seconds=12.0,
                       swaps={300: ('dc_fxlms', cfg, False)})
    assert rt.ctrl.name == 'dc_fxlms'
    assert rt.ctrl.ctx.paths.meta['source'] == 'identified'
    assert np.all(metrics.nr_db(res.d, res.e) > 15)


def test_decnet_lms_identifies_trains_on_the_model_and_falls_back_meanwhile(room):
    """DecNet trained on the measured model lands after its measured training time;
    c_fxlms on the same model drives until then; the cabin is never louder than off."""
    res, rt = _session(room, 'decnet_lms', 'identify', seconds=60.0)
    swaps = [e for e in rt.events if e.kind == 'swap']
    assert [s.new for s in swaps] == ['c_fxlms', 'decnet_lms']
    assert swaps[1].frame > swaps[0].frame  # landed later, after training
    assert rt.ctrl.ctx.paths.meta['source'] == 'identified'
    assert longest_louder_s(res.d + res.eta, res.e, room.fs) <= 1.0
    known, _ = _session(room, 'decnet_lms', 'paths', seconds=30.0)
    tail = slice(-int(8 * room.fs), None)
    nr_i = metrics.nr_db(res.d[:, tail], res.e[:, tail], tail=1.0)
    nr_k = metrics.nr_db(known.d[:, tail], known.e[:, tail], tail=1.0)
    assert np.all(nr_i > nr_k - 1.5), (nr_i, nr_k)


# -- bad values ------------------------------------------------------------------------------

@pytest.mark.parametrize('kw', [{'aux_db': 5.0}, {'aux_db': -100.0}, {'seconds': 0.0},
                                {'seconds': float('nan')}, {'taps': -1}, {'taps': 2.5},
                                {'forget_s': 0.0}, {'solve_s': 0.0}, {'solve_s': 0.005},
                                {'taps': 8193}, {'primary_taps': 8193},
                                {'target_db': 0.5}, {'target_db': -81.0}])
def test_bad_identify_settings_are_refused(kw):
    with pytest.raises(IdentifyError, match=next(iter(kw))):
        IdentifyConfig(**kw)


def test_the_longest_settings_are_accepted():
    """The ranges' ends are in them: 8192 taps, a solve every 0.01 s."""
    cfg = IdentifyConfig(taps=8192, primary_taps=8192, solve_s=0.01)
    assert cfg.secondary_taps(2000) == cfg.primary_length(2000) == 8192


def test_the_model_keeps_the_taps_up_to_the_last_significant_one_plus_the_guard():
    """support: with exact data every nonzero tap stands out; the model keeps up to the
    last one, plus ``guard`` taps (here: taps 0..5 nonzero of 16, guard 4 -> 10)."""
    rng = np.random.default_rng(9)
    K, R, Ls, Lp, n = 2, 1, 16, 4, 3000
    S = np.zeros((K, K, Ls))
    S[..., :6] = rng.standard_normal((K, K, 6))
    P = rng.standard_normal((K, R, Lp))
    x, u = rng.standard_normal((R, n)), rng.standard_normal((K, n))
    e = plant.StreamingFIR(S)(u) + plant.StreamingFIR(P)(x) + \
        1e-6 * rng.standard_normal((K, n))
    est = JointLS(K, R, Ls, Lp)
    est.update(x, u, e)
    S_hat, _, res = est.solve()
    assert est.support(S_hat, res, guard=4) == 10
    assert est.support(S_hat, res, guard=0) == 6
    assert est.support(S_hat, res, guard=40) == Ls


def test_a_session_on_an_unchanged_model_hands_nothing_over(room):
    """Started on the exact model of an unchanged plant (``start``), the self-calibration
    tracks for 12 s (longer than its identify_seconds) and hands over no model: no
    refinement, no drift, no change."""
    fs, N = room.fs, 32
    pl = plant.Plant(room)
    sig = plant.make_signals(room, 'white', int(12 * fs), seed=4)
    sc = SelfCal(IdentifyConfig(seconds=5.0), fs, room.K, room.R, N, start=room)
    for b in range(int(12 * fs / N)):
        sl = slice(b * N, (b + 1) * N)
        v = sc.aux(b)
        e = pl.error(v, sig.d[:, sl], sig.eta[:, sl])
        sc.observe(b, sig.x[:, sl], v, e)
        assert sc.take_update() is None, b
    assert sc.phase == 'track' and sc.sigma > 0


def test_a_model_file_of_another_k_or_fs_is_refused(room, tmp_path):
    one = room.channel(0).save(tmp_path / 'k1.npz')
    fs4 = PathSet(room.primary, room.secondary, 4000, {'name': 'fs4'}).save(
        tmp_path / 'fs4.npz')
    from anc_core.host import resolve_model
    from anc_core.session import SessionConfig

    session = SessionConfig.for_paths(room, 32)
    for f in (one, fs4):
        with pytest.raises(ControllerError, match='secondary model .*do not fit'):
            resolve_model(str(f), session, announced=room)
    with pytest.raises(ControllerError, match='secondary model'):
        resolve_model('nosuch.npz', session, announced=room)
    with pytest.raises(IdentifyError, match='K 1'):
        SelfCal(IdentifyConfig(), room.fs, 2, 1, 32, start=paths.load(one))


def test_jittered_builtin_spec(room):
    j = pathsets.resolve('room~11')
    assert j.digest() == pathsets.builtin('room', seed=11).digest() != room.digest()
    for bad in ('room~', 'room~-1', 'room~1.5'):
        with pytest.raises(paths.PathSetError, match='seed'):
            pathsets.resolve(bad)


def test_a_decoupler_that_cannot_be_causal_is_refused_and_c_fxlms_drives():
    """5 ms of latency on room: the secondary paths take longer than the primary path, so
    no decoupler to tau < primary delay exists. With the exact model the build says why;
    with a measured one the fallback (c_fxlms, which learns the delay) drives instead."""
    plant_ps = latency_set(pathsets.builtin('room'), 5.0)
    paper = ControllerConfig(**PAPER_FORM)
    for alg in ('decnet_lms', 'inverse_fxlms'):
        with pytest.raises((ControllerError, ValueError), match='cannot decouple'):
            _session(plant_ps, alg, 'paths', seconds=1.0, cfg=paper)
        res, rt = _session(plant_ps, alg, 'identify', seconds=15.0, cfg=paper)
        failed = [e for e in rt.events if e.kind == 'build_failed']
        assert failed and failed[0].algorithm == alg and 'cannot decouple' in failed[0].reason
        assert rt.ctrl.name == host.FALLBACK
        assert np.all(metrics.nr_db(res.d, res.e) > 5)  # c_fxlms on that plant: about 9 dB
    # decnet_lms's default decoupler removes the crosstalk only (the direct paths' delay
    # stays in G): it builds on that plant and controls it as c_fxlms does
    res, _ = _session(plant_ps, 'decnet_lms', 'paths', seconds=15.0)
    ref, _ = _session(plant_ps, 'c_fxlms', 'paths', seconds=15.0)
    tail = slice(res.d.shape[1] // 2, None)
    assert np.all(metrics.nr_db(res.d[:, tail], res.e[:, tail])
                  > metrics.nr_db(ref.d[:, tail], ref.e[:, tail]) - 2.0)


# -- measures and the schedule's timing --------------------------------------------------------

def test_relative_change_is_the_distance_over_the_old_models_energy():
    """10 log10(|S_new - S_old|^2 / |S_old|^2): a model 10 % off is -20 dB whatever its
    gain and signs; models of different lengths compare as zero-padded (the taps one of
    them lacks are zero)."""
    rng = np.random.default_rng(8)
    S = rng.standard_normal((2, 2, 12))
    for c in (1e-3, 1.0, -50.0):
        assert identify.relative_change_db(1.1 * c * S, c * S) == pytest.approx(-20.0)
    tail = 0.01 * rng.standard_normal((2, 2, 4))
    longer = np.concatenate([S, tail], axis=-1)
    want = 10 * np.log10(np.sum(tail ** 2) / np.sum(S ** 2))
    assert identify.relative_change_db(longer, S) == pytest.approx(want)
    want_cut = 10 * np.log10(np.sum(S[..., 8:] ** 2) / np.sum(S ** 2))
    assert identify.relative_change_db(S[..., :8], S) == pytest.approx(want_cut)


def test_warm_up_runs_up_to_the_first_hand_over_for_any_solve_interval(monkeypatch):
    """warm_up runs every numerical step of a self-calibration once, up to the hand-over
    of its first model, with a solve every 0.25 s as with one every 2 s."""
    handed = []
    take = SelfCal.take_update

    def spy(self):
        upd = take(self)
        if upd is not None:
            handed.append(upd)
        return upd

    monkeypatch.setattr(SelfCal, 'take_update', spy)
    for solve_s in (0.25, 2.0):
        handed.clear()
        identify.warm_up(IdentifyConfig(solve_s=solve_s), 2000, 2, 1, 32)
        assert [u.reason for u in handed] == ['start-up'], solve_s


def spy_solves(monkeypatch, now) -> list:
    """The frames (``now()`` when asked) at which the estimate's solves are asked for."""
    asked = []
    solve_later = JointLS.solve_later

    def spy(self, with_var=True):
        asked.append(now())
        return solve_later(self, with_var)

    monkeypatch.setattr(JointLS, 'solve_later', spy)
    return asked


def test_the_first_solve_of_start_up_comes_once_solve_s_has_passed(monkeypatch):
    """The model is solved (and the aux noise re-aimed) every solve_s: the first solve of
    the start-up is asked for at the first frame boundary at or past solve_s into it,
    never one frame earlier (here with intervals that are not a whole number of frames),
    and acted on (the aux level moves) ``solve_lag`` frames later."""
    fs, N = 2000, 64
    rng = np.random.default_rng(5)
    asked = spy_solves(monkeypatch, lambda: frame)
    for solve_s in (0.0645, 0.1, 0.25):
        sc = SelfCal(IdentifyConfig(solve_s=solve_s), fs, 2, 1, N)
        start = first = None
        asked.clear()
        for frame in range(100):
            sigma = sc.sigma
            sc.observe(frame, rng.standard_normal((1, N)), sc.aux(frame),
                       rng.standard_normal((2, N)))
            if start is None and sc.phase == 'start-up':
                start = frame + 1  # the first frame of the start-up
            elif start is not None and sc.sigma != sigma:
                first = frame  # the frame whose close acted on the solve
                break
        n = round(solve_s * fs)
        b = asked[0]  # the frame whose close asked for the solve
        assert (b - start) * N < n <= (b + 1 - start) * N, (solve_s, start, b)
        assert sc.solve_lag == round(identify.SOLVE_LAG_S * fs / N)
        assert first == b + sc.solve_lag, (solve_s, b, first)


def test_the_solve_runs_off_the_frame_path_and_its_speed_changes_no_decision(room,
                                                                             monkeypatch):
    """The solves run on the solve thread, never on the thread that hands in the frames,
    and a solve thread ten times slower than a frame takes every decision (the aux level,
    the hand-over, its model) at the same frame with the same numbers."""
    import threading
    import time

    fs, N = room.fs, 32
    from anc_core import estimator

    solve = estimator._solve_normal
    threads = []

    def slow(*a):
        threads.append(threading.current_thread().name)
        if slow.delay:
            time.sleep(slow.delay)
        return solve(*a)

    monkeypatch.setattr(estimator, '_solve_normal', slow)

    def session(delay):
        slow.delay = delay
        threads.clear()
        rng = np.random.default_rng(8)
        pl = plant.Plant(room)
        sc = SelfCal(IdentifyConfig(seconds=1.5), fs, room.K, room.R, N)
        trace = []
        for b in range(int(2.5 * fs / N)):
            v = sc.aux(b)
            x = rng.standard_normal((room.R, N))
            e = pl.error(v, 0.1 * rng.standard_normal((room.K, N)),
                         1e-3 * rng.standard_normal((room.K, N)))
            sc.observe(b, x, v, e)
            trace.append(sc.sigma)
            upd = sc.take_update()
            if upd is not None:
                return trace, b, upd.paths.secondary
        raise AssertionError('no hand-over')

    fast_trace, fast_b, fast_S = session(0.0)
    assert threads and threading.current_thread().name not in threads
    assert all(t.startswith('anc-identify-solve') for t in threads)
    slow_trace, slow_b, slow_S = session(10 * N / fs)
    assert slow_b == fast_b
    assert slow_trace == fast_trace
    np.testing.assert_array_equal(slow_S, fast_S)


def test_a_rise_built_within_a_fraction_of_the_running_average_is_a_change(room):
    """docs/selfcal.md: a change is a rise of 10 dB of the prediction residual over its
    running level (30-ms against 2-s averages), held for 0.1 s. A 13-dB rise in two steps
    (7 dB, then 6 dB 0.4 s later) is a change: the 2-s level has barely followed the first
    step; the same two steps 2 s apart are not (the level followed the first one)."""
    from anc_core.session import ChangeDetected
    fs, N = room.fs, 32
    frame_s = N / fs
    for apart_s, change in ((0.4, True), (2.0, False)):
        # (the detector runs on every frame, apart from the solves: none in these 4 s)
        sc = SelfCal(IdentifyConfig(solve_s=10.0), fs, room.K, room.R, N, start=room)
        x, u = np.zeros((room.R, N)), np.zeros((room.K, N))  # the model predicts zero
        t1 = 1.0  # (armed after 0.5 s on the steady level)
        detected = []
        for b in range(int((t1 + apart_s + 0.5) / frame_s)):
            t = b * frame_s
            p = 1.0 if t < t1 else 5.0 if t < t1 + apart_s else 20.0  # 0, 7, 13 dB
            sc.observe(b, x, u, np.full((room.K, N), np.sqrt(p)))
            detected += [ev for ev in sc.drain() if isinstance(ev, ChangeDetected)]
        assert bool(detected) is change, (apart_s, detected)
        if change:
            assert t1 + apart_s < detected[0].frame * frame_s < t1 + apart_s + 0.2
            # the rise it reports: at least the 10 dB that flags it, at most the 13 dB
            # from the steady level to the last
            assert 10.0 <= detected[0].rise_db <= 10 * np.log10(20.0) + 0.05


def test_a_model_update_is_immutable(room):
    """A ModelUpdate is handed from the self-calibration to the runtime and the build: no
    one may change it on the way."""
    import dataclasses
    upd = identify.ModelUpdate(3, room, 'start-up', float('nan'))
    with pytest.raises(dataclasses.FrozenInstanceError):
        upd.reason = 'drift'


def test_identify_config_is_immutable():
    """IdentifyConfig is a frozen setting: a session's settings cannot be changed under it."""
    import dataclasses

    from anc_core.identify import IdentifyConfig
    cfg = IdentifyConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.aux_db = 0.0


@pytest.mark.parametrize('online', [True, False])
def test_the_aux_noise_plays_at_start_up_and_while_tracking_only_when_online(room, online):
    """The auxiliary noise: silent in the quiet phase, playing during the start-up
    identification whether or not the model is tracked online, and during control only
    when it is (online=False: control runs on the start-up model with nothing added)."""
    sc = SelfCal(IdentifyConfig(seconds=1.0, online=online), room.fs, room.K, room.R, 32,
                 start=None)
    rng = np.random.default_rng(0)
    phases = {}
    for b in range(400):
        v = sc.aux(b)
        phases.setdefault(sc.phase, []).append(float(np.max(np.abs(v))))
        e = rng.standard_normal((room.K, 32)) + v[::-1]
        sc.observe(b, rng.standard_normal((room.R, 32)), v, e)
        if sc.take_update() is not None:
            sc.adopted(sc.model or identify.placeholder_model(room.fs, room.K, room.R))
    assert max(phases['quiet']) == 0.0
    assert max(phases['start-up']) > 0.0
    assert 'track' in phases and (max(phases['track']) > 0.0) is online


def test_an_exact_estimate_of_a_silent_path_has_no_misalignment():
    """A path with no energy (a speaker that does not reach a mic) estimated as zero is
    no error (the floor, -300 dB), not NaN; any estimate of it is an error above it."""
    S = np.zeros((2, 2, 8))
    S[0, 0, 1] = S[1, 1, 1] = 1.0
    m = identify.misalignment_db(S.copy(), S)
    assert np.all(np.isfinite(m)) and np.all(m <= -300.0)
    off = S.copy()
    off[0, 1, 3] = 1e-3
    assert identify.misalignment_db(off, S)[0, 1] > 0


def test_with_a_given_model_the_first_tracking_solve_comes_after_solve_s(room):
    """A session that starts on a model (``start``) tracks from its first frame: the
    first solve is asked for at the close of the frame that completes solve_s of signal,
    here exactly 8 frames of 64 samples, and the aux noise aimed ``solve_lag`` (3) frames
    later."""
    fs, N = room.fs, 64
    rng = np.random.default_rng(6)
    sc = SelfCal(IdentifyConfig(solve_s=8 * N / fs), fs, room.K, room.R, N, start=room)
    assert sc.phase == 'track' and sc.sigma == 0
    first = None
    for b in range(20):
        sc.observe(b, rng.standard_normal((room.R, N)), sc.aux(b),
                   rng.standard_normal((room.K, N)))
        if sc.sigma > 0:
            first = b
            break
    assert sc.solve_lag == 3
    assert first == 7 + 3


def test_jointls_with_one_tap_each_keeps_no_history_and_solves_exactly():
    """Ls = Lp = 1 (a gain per path): the histories stay empty over any number of blocks,
    and the solve recovers the gains."""
    rng = np.random.default_rng(3)
    K, R = 2, 1
    S, P = rng.standard_normal((K, K, 1)), rng.standard_normal((K, R, 1))
    est = JointLS(K, R, 1, 1)
    for _ in range(5):
        x, u = rng.standard_normal((R, 32)), rng.standard_normal((K, 32))
        e = np.einsum('kl,ln->kn', S[..., 0], u) + np.einsum('kr,rn->kn', P[..., 0], x)
        est.update(x, u, e)
    assert est.hx.shape == (R, 0) and est.hu.shape == (K, 0)
    S_hat, P_hat, _ = est.solve()
    np.testing.assert_allclose(S_hat, S, atol=1e-8)
    np.testing.assert_allclose(P_hat, P, atol=1e-8)


def test_jointls_forgets_per_sample_as_a_weighted_least_squares_does():
    """With forgetting, JointLS's solve is the least-squares fit with the equation of every
    sample weighted forget ** (samples that came after it), computed here from the rows
    directly (numpy lstsq on the weighted rows): two systems in turn, in blocks of several
    sizes, so the weighting decides the answer."""
    rng = np.random.default_rng(5)
    K, R, Ls, Lp = 2, 1, 4, 3
    forget = 0.99
    est = JointLS(K, R, Ls, Lp, forget=forget)
    rows, targets = [], []
    for i, B in enumerate((16, 5, 16, 1, 33, 16) * 2):
        if i % 6 == 0:
            S, P = rng.standard_normal((K, K, Ls)), rng.standard_normal((K, R, Lp))
        x, u = rng.standard_normal((R, B)), rng.standard_normal((K, B))
        A = est.rows(x, u)
        e = (A @ np.concatenate([S.transpose(1, 2, 0).reshape(K * Ls, K),
                                 P.transpose(1, 2, 0).reshape(R * Lp, K)])).T
        e += 0.3 * rng.standard_normal(e.shape)
        est.update(x, u, e)
        rows.append(A)
        targets.append(e.T)
    n = sum(a.shape[0] for a in rows)
    w = np.sqrt(forget ** np.arange(n - 1, -1, -1.0))
    theta, *_ = np.linalg.lstsq(np.vstack(rows) * w[:, None],
                                np.vstack(targets) * w[:, None], rcond=None)
    S_hat, P_hat, _ = est.solve()
    S_ls = theta[:K * Ls].reshape(K, Ls, K).transpose(2, 0, 1)
    P_ls = theta[K * Ls:].reshape(R, Lp, K).transpose(2, 0, 1)
    np.testing.assert_allclose(S_hat, S_ls, atol=1e-9)
    np.testing.assert_allclose(P_hat, P_ls, atol=1e-9)


def test_silent_microphones_hold_the_identification_until_they_hear_the_plant(freefield):
    """The error microphones are disconnected (all zeros) for the first 3 s: the
    identification has no level to aim its aux noise at, so it waits in its quiet phase
    (no model, no IdentifyFailed, no error) from a fresh estimate; once they hear the plant
    it identifies the true paths."""
    from anc_core.session import IdentifyFailed

    ps = freefield
    N = 32
    n = int(9.0 * ps.fs) // N * N
    sig = plant.make_signals(ps, 'white', n, seed=2)
    pl = plant.Plant(ps)
    sc = SelfCal(IdentifyConfig(seconds=1.5), ps.fs, ps.K, ps.R, N)
    events, upd = [], None
    for b in range(n // N):
        sl = slice(b * N, (b + 1) * N)
        v = sc.aux(b)
        e = pl.error(v, sig.d[:, sl], sig.eta[:, sl])
        if b * N < 3 * ps.fs:
            e = np.zeros_like(e)
            assert sc.phase == 'quiet' and not np.any(v)
        sc.observe(b, sig.x[:, sl], v, e)
        events += sc.drain()
        upd = sc.take_update()
        if upd is not None:
            break
    assert not [ev for ev in events if isinstance(ev, IdentifyFailed)]
    assert upd is not None and upd.frame * N > 3 * ps.fs
    mis = identify.misalignment_db(upd.paths.secondary, ps.secondary)
    assert np.all(np.diag(mis) < -20) and np.all(mis < -10), mis  # (1.5 s of data)


def test_an_estimate_with_no_direct_path_is_not_handed_over():
    """A solution whose direct paths are all zero (the aux noise never reached the mics)
    is no model: an IdentifyFailed event, the quiet phase again, no exception."""
    from anc_core.session import IdentifyFailed

    sc = SelfCal(IdentifyConfig(seconds=1.0), 2000, 2, 1, 32)
    S = np.zeros((2, 2, sc.Ls))
    S[0, 1, 3] = 0.5  # a cross path only
    sol = identify.Solution(S, np.zeros((2, 1, sc.Lp)), np.ones(2), None)
    sc.phase = 'start-up'
    sc._identified(100, sol)
    assert sc.take_update() is None and sc.phase == 'quiet'
    assert [type(ev) for ev in sc.drain()] == [IdentifyFailed]


def test_the_lagged_normal_equations_and_cholesky_solve_equal_a_direct_least_squares():
    """Blocks of several sizes with forgetting, some lost (None), the rate of forgetting
    changed and the estimate reset midway: G gathered from the lagged correlations, the
    solve, its residual and the taps' variance equal numpy's product, least squares and
    inverse on the explicitly weighted rows (each weighted forget ** the samples after
    it, lost ones counted; a lost row has no equation)."""
    rng = np.random.default_rng(41)
    K, R, Ls, Lp = 2, 1, 6, 9
    est = identify.JointLS(K, R, Ls, Lp, forget=0.999)
    rows, errs, keep, lams = [], [], [], []
    for i, B in enumerate((5, 32, 1, 17, 32, 64, 3) * 4):
        if i == 7:
            est.forget = 0.99  # folded: the equations so far keep their weights
        if i == 14:
            est.reset()  # the rows before are gone; the histories stay
            rows, errs, keep, lams = [], [], [], []
        x, u = rng.standard_normal((R, B)), rng.standard_normal((K, B))
        e = rng.standard_normal((K, B))
        lost = B == 3
        rows.append(est.rows(x, u))
        est.update(x, u, None if lost else e)
        errs.append(e)
        keep += [not lost] * B
        lams += [est.forget] * B
    # each row's weight: the product of the forgetting of every sample after it
    lam = np.array(lams)
    w = np.append(np.cumprod(lam[::-1])[::-1][1:], 1.0) * np.array(keep)
    sol = est.solve_later().result()
    A = np.concatenate(rows) * np.sqrt(w)[:, None]
    E = np.concatenate(errs, axis=1).T * np.sqrt(w)[:, None]
    theta = np.linalg.lstsq(A, E, rcond=None)[0]  # (M, K)
    np.testing.assert_allclose(sol.S, theta[:K * Ls].T.reshape(K, K, Ls), rtol=1e-8,
                               atol=1e-10)
    np.testing.assert_allclose(sol.P, theta[K * Ls:].T.reshape(K, R, Lp), rtol=1e-8,
                               atol=1e-10)
    np.testing.assert_allclose(est.weight, np.sum(w), rtol=1e-12)
    res = np.sum((E - A @ theta) ** 2, axis=0) / est.weight
    np.testing.assert_allclose(sol.res, res, rtol=1e-6)
    var = np.diag(np.linalg.inv(A.T @ A))[:K * Ls].reshape(K, Ls)
    np.testing.assert_allclose(sol.var, var, rtol=1e-6)
    np.testing.assert_allclose(est.G, A.T @ A, rtol=1e-10, atol=1e-10)


def test_tracking_a_model_that_holds_solves_every_fifth_of_its_memory(room, monkeypatch):
    """Tracking a model that holds, the estimate is solved every forget_s / 5 (the aux
    noise aimed first, at solve_s): a change is caught frame by frame by the residual,
    not by a solve. The solves come at exactly those frames."""
    fs, N = room.fs, 64
    asked = spy_solves(monkeypatch, lambda: frame)
    cfg = IdentifyConfig(solve_s=8 * N / fs, forget_s=2.0)
    sc = SelfCal(cfg, fs, room.K, room.R, N, start=room)
    n = int(3.0 * fs) // N * N
    sig = plant.make_signals(room, 'white', n, seed=3)
    pl = plant.Plant(room)
    for frame in range(n // N):
        sl = slice(frame * N, (frame + 1) * N)
        v = sc.aux(frame)
        sc.observe(frame, sig.x[:, sl], v, pl.error(v, sig.d[:, sl], sig.eta[:, sl]))
    assert not sc.drain()  # (the model held: no change, no drift)
    every = round(cfg.forget_s / identify.TRACK_SOLVES_PER_MEMORY * fs)  # 800 samples
    assert asked[0] == 7  # solve_s: 8 frames
    gaps = np.diff(asked) * N
    assert np.all((gaps >= every) & (gaps < every + N)), gaps


def test_the_prediction_of_a_block_is_its_regressor_rows_times_the_model():
    """JointLS.prediction (the change detector's model output, one kernel over the
    signals' history) equals the block's regressor rows times theta, for blocks of any
    size, the first ones reaching into the zero history."""
    rng = np.random.default_rng(9)
    K, R, Ls, Lp = 2, 2, 5, 7
    est = JointLS(K, R, Ls, Lp)
    theta = rng.standard_normal((K, est.M))
    for B in (1, 3, 16, 2, 40):
        x, u = rng.standard_normal((R, B)), rng.standard_normal((K, B))
        A = est.rows(x, u)
        est.update(x, u, rng.standard_normal((K, B)))
        np.testing.assert_allclose(est.prediction(theta), (A @ theta.T).T, rtol=1e-12,
                                   atol=1e-12)
