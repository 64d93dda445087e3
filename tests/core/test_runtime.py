"""The controller's frame state machine and the simulator's drive gate, without DDS:
acceptance of frames, arrival orders, gaps, swaps and the guard."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from anc_core import controllers, engine, metrics, pathsets, plant, runtime
from anc_core.controllers import ControllerConfig
from anc_core.session import (
    BackOff,
    GuardTrip,
    Hold,
    Rejected,
    SessionConfig,
    SessionError,
    Swap,
    event_from_dict,
)

N = 32


def _session(ps, **kw):
    return SessionConfig.for_paths(ps, N, **kw)


def _runtime(ps, alg='c_fxlms', cfg=None, **kw):
    cfg = cfg or ControllerConfig(L=64)
    ctrl = controllers.make(alg, cfg, ps)

    def build(name, c):
        return controllers.make(name, c, ps)

    skw = {k: kw.pop(k) for k in ('publish_disturbance', 'mode') if k in kw}
    skw['source'] = 'sim'  # the token the simulator announces in /anc/config
    return runtime.ControllerRuntime(_session(ps, **skw), ctrl,
                                     controllers.default_output_limit(ps), build=build,
                                     **kw)


def lockstep(ps, rt, sig, frames, hostile=None, with_d=True, t0=0.0):
    """The simulator's lockstep loop around a runtime; ``hostile(b, rt)`` may inject
    frames before each reference. Returns e (K, frames*N) and u."""
    pl = plant.Plant(ps)
    e_all = np.zeros((ps.K, frames * N))
    u_all = np.zeros((ps.K, frames * N))
    now = t0
    for b in range(frames):
        sl = slice(b * N, (b + 1) * N)
        if hostile:
            hostile(b, rt)
        rt.reference(b, sig.x[:, sl], 'sim')
        out = rt.step(now)
        assert [o[0] for o in out] == [b], (b, [o[0] for o in out])
        u = out[0][1]
        e = pl.error(u, sig.d[:, sl], sig.eta[:, sl])
        rt.error(b, e, 'sim')
        if with_d:
            rt.disturbance(b, sig.d[:, sl], 'sim')
        assert rt.step(now) == []
        e_all[:, sl], u_all[:, sl] = e, u
        now += 1e-3
    return e_all, u_all


def test_session_config_round_trip_and_errors(room):
    s = _session(room, reference_rms=(1.0,))
    assert SessionConfig.from_json(s.to_json()) == s
    d = s.to_dict()
    d['rerun_of'] = 'bags/x'  # newer keys are kept
    assert SessionConfig.from_dict(d).extra == {'rerun_of': 'bags/x'}
    for bad, msg in [({'version': 42}, 'version 42'), ({'N': 0}, 'N must be'),
                     ({'mode': 'fast'}, 'mode must be'), ({'fs': '2000'}, 'fs must be'),
                     ({'reference_rms': [1, 2]}, 'reference_rms'),
                     ({'reference_rms': [-1.0]}, 'reference_rms'),
                     ({'reference_rms': [0.0]}, 'reference_rms'),
                     ({'seconds': '60'}, 'seconds must be a number'),
                     ({'seconds': True}, 'seconds must be a number'),
                     ({'eta_db': float('nan')}, 'eta_db must be a number')]:
        with pytest.raises(SessionError, match=msg):
            SessionConfig.from_dict({**s.to_dict(), **bad})
    with pytest.raises(SessionError, match='lacks'):
        SessionConfig.from_dict({'fs': 2000})
    with pytest.raises(SessionError, match='not valid JSON'):
        SessionConfig.from_json('{')


def test_events_round_trip_as_key_values():
    for ev in (Swap(3, 'c_fxlms', 'off', 0.1, True, 'mu'), GuardTrip(7, 'x', 'muted'),
               BackOff(9, 0.5, 0.25), Rejected(2, 'reference', 'dup')):
        assert event_from_dict(ev.as_dict()) == ev


def test_runtime_equals_the_offline_engine(room):
    sig = plant.make_signals(room, 'white', 200 * N, seed=3)
    rt = _runtime(room)
    e, _ = lockstep(room, rt, sig, 200)
    res = engine.run(room, 'c_fxlms', sig, ControllerConfig(L=64), frame_size=N)
    np.testing.assert_allclose(e, res.e, rtol=0, atol=1e-12)
    assert rt.stats['adapted'] == 200 and rt.stats['rejected'] == 0


def test_future_stamps_and_impostors_never_move_the_clock(room):
    sig = plant.make_signals(room, 'white', 120 * N, seed=4)
    clean, _ = lockstep(room, _runtime(room), sig, 120)

    def hostile(b, rt):
        junk = np.full((room.R, N), 5.0)
        rt.reference(b + 10_000, junk, 'sim')  # a future stamp from the session's source
        rt.reference(b + 3, junk, 'impostor')  # another publisher, plausible stamp
        rt.error(b, np.full((room.K, N), 9.0), 'impostor')  # a second "simulator"
        rt.error(b + 5, np.zeros((room.K, N)), 'sim')  # an error for a frame not driven

    rt = _runtime(room)
    e, _ = lockstep(room, rt, sig, 120, hostile)
    np.testing.assert_array_equal(e, clean)
    assert rt.stats['rejected'] == 4 * 120 and rt.stats['adapted'] == 120
    kinds = {ev.reason.split(' ')[0] for ev in rt.events if isinstance(ev, Rejected)}
    assert kinds >= {'from', 'for'}


def test_a_lost_error_frame_is_skipped_and_counted(room):
    sig = plant.make_signals(room, 'white', 10 * N, seed=1)
    rt = _runtime(room, error_wait_s=0.5)
    pl = plant.Plant(room)
    rt.reference(0, sig.x[:, :N], 'sim')
    (b, u), = rt.step(0.0)
    rt.reference(1, sig.x[:, N:2 * N], 'sim')  # error 0 never comes
    assert rt.step(0.1) == []  # waits
    assert rt.step(0.4) == []
    out = rt.step(0.7)
    assert [o[0] for o in out] == [1]
    assert rt.stats['skipped_updates'] == 1
    skipped = [ev for ev in rt.events if type(ev).__name__ == 'Skipped']
    # lockstep: lost, not late (a realtime session says '(late)')
    assert [(ev.frame, ev.reason) for ev in skipped] == [(0, 'error frame missing')]
    e = pl.error(out[0][1], sig.d[:, N:2 * N], sig.eta[:, N:2 * N])
    assert rt.error(1, e, 'sim')


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_any_arrival_order_gives_the_same_session(data):
    ps = pathsets.builtin('freefield')
    frames = 12
    sig = plant.make_signals(ps, 'white', frames * N, seed=2)
    ref_e, _ = lockstep(ps, _runtime(ps, cfg=ControllerConfig(L=16)), sig, frames)
    rt = _runtime(ps, cfg=ControllerConfig(L=16))
    pl = plant.Plant(ps)
    # references may come early (within the window), in any order, some twice; each error
    # comes once its drive is out; disturbance frames anywhere.
    order = data.draw(st.permutations(range(frames)))
    dup = data.draw(st.sets(st.integers(0, frames - 1), max_size=3))
    for b in order:
        rt.reference(b, sig.x[:, b * N:(b + 1) * N], 'sim')
        if b in dup:
            rt.reference(b, sig.x[:, b * N:(b + 1) * N], 'sim')
    e = np.zeros((ps.K, frames * N))
    done = 0
    while done < frames:
        out = rt.step(0.0)
        assert len(out) <= 1
        for b, u in out:
            sl = slice(b * N, (b + 1) * N)
            e[:, sl] = pl.error(u, sig.d[:, sl], sig.eta[:, sl])
            if data.draw(st.booleans()):
                rt.disturbance(b, sig.d[:, sl], 'sim')
            rt.error(b, e[:, sl], 'sim')
            done += 1
    np.testing.assert_array_equal(e, ref_e)
    assert rt.stats['rejected'] == len(dup)


def test_swap_lands_at_a_frame_boundary(room):
    sig = plant.make_signals(room, 'white', 60 * N, seed=5)
    rt = _runtime(room)

    def hostile(b, rt):
        if b == 20:
            rt.request_swap(controllers.make('off', ControllerConfig(), room), {'algorithm'})

    _, u = lockstep(room, rt, sig, 60, hostile)
    assert np.any(u[:, :20 * N]) and not np.any(u[:, 20 * N:])
    sw = [ev for ev in rt.events if isinstance(ev, Swap)]
    assert len(sw) == 1 and sw[0].frame == 20 and sw[0].new == 'off'


@pytest.mark.parametrize('with_d', [True, False])
def test_guard_contains_a_diverging_step_and_never_crashes(room, with_d):
    # mu 50 (absolute): the controller diverges within frames. The guard trips, backs the
    # step off, and finally holds the drive muted: the error is louder than no control for
    # a bounded time only, with or without /anc/disturbance.
    frames = 1250  # 20 s
    sig = plant.make_signals(room, 'white', frames * N, seed=6)
    rt = _runtime(room, cfg=ControllerConfig(L=64, mu=50.0),
                  publish_disturbance=with_d)
    e, u = lockstep(room, rt, sig, frames, with_d=with_d)
    assert np.all(np.isfinite(e))
    ev = rt.events
    assert any(isinstance(x, GuardTrip) for x in ev)
    assert any(isinstance(x, BackOff) for x in ev)
    assert any(isinstance(x, Hold) for x in ev)
    # the counters the node reports are the events
    assert rt.stats['guard_trips'] == sum(isinstance(x, GuardTrip) for x in ev)
    assert rt.stats['back_offs'] == sum(isinstance(x, BackOff) for x in ev)
    # as the manual says (docs/graph.md): after 4 halvings the next trip holds
    kinds = [x.kind for x in ev if isinstance(x, (BackOff, Hold))]
    assert kinds[:5] == ['back_off'] * 4 + ['hold'], kinds
    # frames louder than no control (by 1 dB), in seconds
    d_pow = np.mean(sig.d.reshape(room.K, frames, N) ** 2, axis=2)
    e_pow = np.mean(e.reshape(room.K, frames, N) ** 2, axis=2)
    louder_s = np.sum(np.any(e_pow > d_pow * 10 ** 0.1, axis=0)) * N / room.fs
    assert louder_s <= rt.guard.louder_bound_s(N / room.fs), louder_s
    assert np.mean(metrics.nr_db(sig.d[:, -10_000:], e[:, -10_000:])) > -0.5  # held: off


def test_guard_slow_criterion_catches_a_steady_6_db_too_loud(room):
    # A controller whose weights are the negated converged ones plays +d instead of -d: the
    # cabin is a steady 6 dB louder than no control, far below the fast criterion (30 dB),
    # and the step is too small to adapt out of it. Only the slow criterion ("louder by
    # louder_db for louder_s") can catch it: it must trip within louder_s (+ the 0.25-s
    # smoothing), mute and reset, and the cabin is no louder than off afterwards.
    # The flip comes after 2 s of good control, so the guard's smoothed level has to
    # follow the error up from 24 dB below no control.
    frames = 625  # 10 s
    sig = plant.make_signals(room, 'white', 2 * frames * N, seed=16)
    rt = _runtime(room, cfg=ControllerConfig(L=160))
    lockstep(room, rt, sig, frames)
    W = rt.ctrl.W.copy()
    rt = _runtime(room, cfg=ControllerConfig(L=160, mu=1e-9, normalized=False))
    rt.ctrl.W[...] = W
    later = plant.Signals(*(a[:, frames * N:] for a in (sig.x, sig.d, sig.eta)))
    good = 125  # 2 s

    def flip(b, rt):
        if b == good:
            rt.ctrl.W[...] = -W

    e, _ = lockstep(room, rt, later, frames, flip)
    settled = slice(good // 2 * N, good * N)  # the second second of good control
    assert np.mean(metrics.nr_db(later.d[:, settled], e[:, settled])) > 15
    trips = [x for x in rt.events if isinstance(x, GuardTrip)]
    assert trips and 'louder than no control' in trips[0].reason, rt.events[:3]
    period = N / room.fs
    assert 0 < (trips[0].frame - good) * period <= rt.guard.louder_s + 0.5, trips[0].frame
    first = (good + int(0.5 / period)) * N  # the first half second: 6 dB louder, as built
    assert np.mean(metrics.nr_db(later.d[:, good * N:first], e[:, good * N:first])) < -4
    after = (trips[-1].frame + 2) * N
    assert np.mean(metrics.nr_db(later.d[:, after:], e[:, after:])) > -0.5


def test_a_silent_drive_never_trips_the_guard(room):
    # 'off' plays zeros: the cabin is at its no-control level by definition, whatever the
    # short-term fluctuations of the error power against the pre-control level estimated
    # from those same frames (no /anc/disturbance; car noise, whose power swings most)
    frames = 3750  # 60 s
    sig = plant.make_signals(room, 'car', frames * N, seed=18)
    rt = _runtime(room, alg='off', publish_disturbance=False)
    lockstep(room, rt, sig, frames, with_d=False)
    assert rt.stats['guard_trips'] == 0, [ev for ev in rt.events if isinstance(ev, GuardTrip)]


def test_the_pre_control_level_without_the_disturbance_topic(room):
    # No /anc/disturbance: the level the guard compares with is that of the frames played
    # with a silent drive (here every frame: the controller is off), an average of their
    # error power, which is the disturbance's and the background's
    frames = 200
    sig = plant.make_signals(room, 'white', frames * N, seed=17)
    rt = _runtime(room, alg='off', publish_disturbance=False)
    lockstep(room, rt, sig, frames, with_d=False)
    tail = slice((frames - 40) * N, None)
    want = np.mean((sig.d[:, tail] + sig.eta[:, tail]) ** 2, axis=1)
    assert rt.zero_frames == frames
    np.testing.assert_allclose(rt.level(), want, rtol=0.25)


def test_guard_trip_on_nan_output_does_not_crash(room):
    class Broken(controllers.REGISTRY['c_fxlms']):
        name = ''

        def _drive(self, x):
            u = super()._drive(x)
            return u * np.nan if self.calls_ == 5 else u

        @property
        def calls_(self):
            self._n = getattr(self, '_n', 0) + 1
            return self._n

    ctrl = Broken(ControllerConfig(L=32), controllers.ControllerContext(room))
    rt = runtime.ControllerRuntime(_session(room), ctrl, 10.0)
    sig = plant.make_signals(room, 'white', 20 * N, seed=7)
    e, u = lockstep(room, rt, sig, 20)
    trips = [x for x in rt.events if isinstance(x, GuardTrip)]
    assert len(trips) == 1 and 'NaN' in trips[0].reason and trips[0].frame == 4
    assert not np.any(u[:, 4 * N:5 * N]) and np.all(np.isfinite(u))


def test_fade_has_no_step_and_holds_the_weights(room):
    sig = plant.make_signals(room, 'white', 200 * N, seed=8)
    rt = _runtime(room)

    def hostile(b, rt):
        if b == 100:
            rt.set_enabled(False, fade_frames=4)
        if b == 150:
            rt.set_enabled(True, fade_frames=4)

    _, u = lockstep(room, rt, sig, 200, hostile)
    assert not np.any(u[:, 104 * N:150 * N])  # off after 4 frames
    assert np.any(u[:, 150 * N:154 * N])
    gain_jump = np.max(np.abs(np.diff(u[:, 99 * N:105 * N], axis=1)))
    assert gain_jump < 4 * np.max(np.abs(np.diff(u[:, 90 * N:99 * N], axis=1)))


def test_drive_gate(room):
    g = runtime.DriveGate(max_abs=100.0, session_source='s1')
    ok = np.zeros((2, N))
    assert 'not from this session' in g.offer(5, ok, 'evil', 5)
    assert 'not from this session' in g.offer(5, ok, '', 5)
    assert 'NaN' in g.offer(5, ok * np.nan, 's1/a', 5)  # a rejected frame locks nothing
    assert g.offer(5, ok, 's1/a', 5) == ''
    assert 'another controller' in g.offer(5, ok, 's1/b', 5)
    assert 'in flight' in g.offer(500, ok, 's1/a', 5)
    assert 'magnitude' in g.offer(5, ok + 1e6, 's1/a', 5)
    assert g.rejected == 6


def test_a_late_joiner_resynchronizes_to_the_session_clock(room):
    # A controller that starts while the session is at frame 500 sees only far-ahead frames:
    # rejected, until RESYNC consecutive ones show a clock (and none came in its window).
    rt = _runtime(room)
    x = np.zeros((room.R, N))
    out = []
    for b in range(500, 500 + runtime.RESYNC + 1):
        rt.reference(b, x, 'sim')
        out += rt.step(0.0)
        if out:
            rt.error(out[-1][0], np.zeros((room.K, N)), 'sim')
            rt.step(0.0)
    assert [o[0] for o in out] == [500 + runtime.RESYNC - 1, 500 + runtime.RESYNC]
    assert rt.stats['gaps'] == 1 and rt.stats['rejected'] == runtime.RESYNC - 1


def test_the_guarded_engine_is_the_runtime_and_the_plain_engine_when_nothing_trips(room):
    sig = plant.make_signals(room, 'white', 100 * N, seed=9)
    res, rt = engine.run_guarded(room, 'c_fxlms', sig, ControllerConfig(L=64), frame_size=N)
    plain = engine.run(room, 'c_fxlms', sig, ControllerConfig(L=64), frame_size=N)
    np.testing.assert_allclose(res.e, plain.e, rtol=0, atol=1e-12)
    assert rt.stats['guard_trips'] == 0 and rt.stats['adapted'] == 100
    # with a diverging step and a swap, it is what the runtime does
    res, rt = engine.run_guarded(room, 'c_fxlms', sig, ControllerConfig(L=64, mu=50.0),
                                 frame_size=N,
                                 swaps={60: ('dc_fxlms', ControllerConfig(L=64), False)})
    kinds = [ev.kind for ev in rt.events]
    assert 'guard_trip' in kinds and 'hold' in kinds and kinds[-1] == 'swap'
    assert res.algorithm == 'dc_fxlms' and np.any(res.u[:, 60 * N:])
    assert np.all(np.isfinite(res.e))


@settings(max_examples=30, deadline=None)
@given(st.data())
def test_junk_and_a_swap_at_any_frame_change_nothing_but_the_swap(data):
    # Far-future and past stamps, malformed frames and impostors between the real frames,
    # and a swap to another controller at a random frame: the session equals the clean one
    # with the same swap, and every junk frame is counted.
    ps = pathsets.builtin('freefield')
    frames = 16
    sig = plant.make_signals(ps, 'white', frames * N, seed=3)
    swap_at = data.draw(st.integers(0, frames - 1))

    def swap(b, rt):
        if b == swap_at:
            rt.request_swap(controllers.make('dc_fxlms', ControllerConfig(L=16), ps),
                            {'algorithm'})

    ref_e, _ = lockstep(ps, _runtime(ps, cfg=ControllerConfig(L=16)), sig, frames, swap)
    junk = data.draw(st.lists(st.tuples(st.integers(0, frames - 1),
                                        st.sampled_from(['future', 'past', 'malformed',
                                                         'impostor'])), max_size=20))
    by_frame = {}
    for b, kind in junk:
        by_frame.setdefault(b, []).append(kind)
    z = np.zeros((ps.R, N))

    def hostile(b, rt):
        swap(b, rt)
        for kind in by_frame.get(b, []):
            if kind == 'future':
                rt.reference(b + 1000, z, 'sim')
            elif kind == 'past' and b > 0:
                rt.reference(b - 1, z, 'sim')
            elif kind == 'past':
                rt.malformed('reference', 'stand-in')
            elif kind == 'malformed':
                rt.malformed('error', 'wrong shape')
            else:
                rt.error(b, np.ones((ps.K, N)), 'impostor')

    rt = _runtime(ps, cfg=ControllerConfig(L=16))
    e, _ = lockstep(ps, rt, sig, frames, hostile)
    np.testing.assert_array_equal(e, ref_e)
    assert rt.stats['rejected'] == len(junk)
    assert sum(isinstance(ev, Swap) for ev in rt.events) == 1


def test_a_back_off_halves_the_step_it_had(room):
    # A normalized default step backs off to half that normalized step (not to an absolute
    # step of the same number), an absolute one to half the absolute step.
    sig = plant.make_signals(room, 'white', 40 * N, seed=11)
    for cfg, normalized in ((ControllerConfig(L=64, mu=1.9, normalized=True), True),
                            (ControllerConfig(L=64, mu=50.0), False)):
        rt = _runtime(room, cfg=cfg, guard=runtime.GuardConfig(guard_db=0.0))
        lockstep(room, rt, sig, 40)
        offs = [ev for ev in rt.events if isinstance(ev, BackOff)]
        assert offs and offs[0].mu_new == cfg.mu / 2
        assert rt.ctrl.normalized is normalized and rt.ctrl.name == 'c_fxlms'


@pytest.mark.parametrize('alg', ['inverse_fxlms', 'decnet_lms'])
@pytest.mark.parametrize('noise', ['white', 'car'])
def test_a_decoupled_controller_taking_over_from_c_fxlms_is_not_a_cold_start(room,
                                                                            monkeypatch,
                                                                            noise, alg):
    """inverse_fxlms swapped in after 15 s of c_fxlms starts from the weights that play
    c_fxlms's drive through its decoupler (S * H ~ z^-tau I): the cabin stays quiet across
    the hand-over, where the same swap from zero weights restarts near 0 dB. On car noise
    c_fxlms drives from the whitened reference (W' * A is what it plays). decnet_lms in its
    default form (updated through G) takes the filters that play the same at every mic
    through G (least squares)."""
    from anc_core.controllers.decoupled import DecoupledLMS

    fs, at = room.fs, int(15 * room.fs / N)

    def nr(window_s, **kw):
        res, rt = engine.run_guarded(room, 'c_fxlms', None, frame_size=N, seconds=17,
                                     seed=0, swaps={at: (alg, ControllerConfig(), False)},
                                     noise=noise, **kw)
        s = at * N
        before = np.mean(metrics.nr_db(res.d[:, s - 2 * fs:s], res.e[:, s - 2 * fs:s]))
        after = np.mean(metrics.nr_db(res.d[:, s:s + int(window_s * fs)],
                                      res.e[:, s:s + int(window_s * fs)]))
        swap = [e for e in rt.events if isinstance(e, Swap)][-1]
        return before, after, swap

    before, mapped, swap = nr(0.5)
    assert swap.new == alg and swap.mapped and not swap.warm
    assert before > {'white': 20.0, 'car': 12.0}[noise]
    assert mapped > before - 8.0  # a hand-over, not a restart
    monkeypatch.setattr(DecoupledLMS, 'adopt_drive', lambda self, old: False)
    _, cold, swap = nr(0.5)
    assert not swap.mapped
    # from zero weights the first half second restarts near 0 dB (decnet_lms's update
    # through G, at a larger step, is at 5-8 dB by then)
    assert cold < {'inverse_fxlms': 3.0, 'decnet_lms': 10.0}[alg], cold
    assert mapped > cold + {'white': 10.0, 'car': 6.0}[noise], (mapped, cold)


def test_a_cold_swap_is_primed_with_the_last_1024_reference_samples(room):
    """docs/selfcal.md: a controller swapped in cold after frames have run starts from the
    session's last 1024 reference samples (its regressors and step normalization full),
    handed over in one call before its first drive; then it drives the frame it landed on."""
    frames, at = 60, 40
    sig = plant.make_signals(room, 'white', frames * N, seed=12)
    new = controllers.make('c_fxlms', ControllerConfig(L=64), room)
    seen = []
    drive = new.drive

    def spy(x):
        seen.append(np.array(x))
        return drive(x)

    new.drive = spy

    def swap(b, rt):
        if b == at:
            rt.request_swap(new, {'algorithm'})

    lockstep(room, _runtime(room), sig, frames, swap)
    np.testing.assert_array_equal(seen[0], sig.x[:, at * N - 1024:at * N])
    np.testing.assert_array_equal(seen[1], sig.x[:, at * N:(at + 1) * N])


def test_a_late_joiner_needs_the_8_consecutive_far_ahead_frames_the_manual_names(room):
    """docs/graph.md: a late joiner resynchronizes after 8 consecutive far-ahead frames of
    the session (none in its window meanwhile): 7 are strays, rejected, and move nothing;
    a frame in the window restarts the count."""
    rt = _runtime(room)
    x = np.zeros((room.R, N))
    for b in range(500, 507):  # 7 consecutive far-ahead frames
        assert not rt.reference(b, x, 'sim')
    assert rt.next_drive == 0 and rt.stats['gaps'] == 0 and rt.stats['rejected'] == 7
    assert rt.reference(0, x, 'sim')  # the session clock is here after all
    (b, _), = rt.step(0.0)
    rt.error(b, np.zeros((room.K, N)), 'sim')
    for b in range(507, 514):  # 7 more: a fresh count, still strays
        assert not rt.reference(b, x, 'sim')
    assert rt.next_drive == 1 and rt.stats['gaps'] == 0
    assert rt.reference(514, x, 'sim')  # the 8th in a row moves the clock
    assert rt.step(0.0)[0][0] == 514 and rt.stats['gaps'] == 1


def test_a_lost_reference_frame_is_one_gap_counted_once(room):
    """A reference frame that never comes: once the next one has waited error_wait_s the
    runtime drives it, with one Gap event; the gap counter the node reports is the number
    of Gap events."""
    from anc_core.session import Gap
    sig = plant.make_signals(room, 'white', 10 * N, seed=13)
    rt = _runtime(room, error_wait_s=0.5)
    pl = plant.Plant(room)
    now = 0.0
    for b in (0, 1, 4, 5):  # frames 2 and 3 are lost
        sl = slice(b * N, (b + 1) * N)
        rt.reference(b, sig.x[:, sl], 'sim')
        out = rt.step(now)
        if not out:
            assert rt.step(now + 0.4) == []  # it waits error_wait_s for frame 2
            out = rt.step(now + 0.6)
        assert [o[0] for o in out] == [b]
        rt.error(b, pl.error(out[0][1], sig.d[:, sl], sig.eta[:, sl]), 'sim')
        rt.step(now)
        now += 1.0
    gaps = [ev for ev in rt.events if isinstance(ev, Gap)]
    assert [(g.frame, g.missing) for g in gaps] == [(2, 2)]
    assert rt.stats['gaps'] == len(gaps) == 1 and rt.stats['adapted'] == 4


def test_a_swap_back_to_a_kind_that_ran_starts_cold_unless_asked_to_resume(room):
    """``parked`` weights are taken back only on request (``resume=True``, a decoupled
    controller after a change of S): a plain swap to a kind that ran before starts from
    zero weights, as a fresh controller of it would."""
    sig = plant.make_signals(room, 'white', 62 * N, seed=14)
    for resume in (None, False, True):
        rt = _runtime(room, alg='inverse_fxlms', cfg=ControllerConfig())

        def to_off(b, rt):
            if b == 60:
                rt.request_swap(controllers.make('off', ControllerConfig(), room),
                                {'algorithm'})

        lockstep(room, rt, sig, 61, to_off)
        parked = rt.parked['inverse_fxlms'][0]['W']
        assert np.any(parked)  # 60 frames of adaptation, parked at the swap to off
        back = controllers.make('inverse_fxlms', ControllerConfig(), room)
        rt.request_swap(back, {'algorithm'}, **({} if resume is None else
                                                {'resume': resume}))
        rt.reference(61, sig.x[:, 61 * N:], 'sim')
        assert [b for b, _ in rt.step(1.0)] == [61]  # it drives frame 61 (not adapted yet)
        sw = [ev for ev in rt.events if isinstance(ev, Swap)][-1]
        assert sw.new == 'inverse_fxlms' and sw.resumed is bool(resume)
        if resume:
            np.testing.assert_array_equal(back.W, parked)
        else:
            assert not np.any(back.W)


def test_a_hand_over_adapts_beside_the_driver_and_takes_over_without_a_dip(room):
    """Asked as a hand-over, inverse_fxlms first adapts beside c_fxlms on the model's
    prediction of its own error and takes over later, once that has settled: every
    quarter-second stays within 6 dB of the NR before, where the swap at once dips
    further (its mapped start is bounded by the decoupler's accuracy)."""
    fs, at = room.fs, int(15 * room.fs / N)

    def run(handover):
        res, rt = engine.run_guarded(room, 'c_fxlms', None, frame_size=N, seconds=22,
                                     seed=0, swaps={at: ('inverse_fxlms', ControllerConfig(),
                                                         False, handover)})
        s, q = at * N, fs // 4
        before = np.mean(metrics.nr_db(res.d[:, s - 2 * fs:s], res.e[:, s - 2 * fs:s]))
        worst = min(np.mean(metrics.nr_db(res.d[:, a:a + q], res.e[:, a:a + q]))
                    for a in range(s, s + 5 * fs, q))
        return before, worst, [e for e in rt.events if isinstance(e, Swap)][-1]

    before, worst, swap = run(True)
    assert swap.new == 'inverse_fxlms' and swap.mapped
    assert 1.0 <= swap.beside_s <= 10.0 and swap.frame > at
    assert swap.frame - at == pytest.approx(swap.beside_s * fs / N, abs=2)
    assert worst > before - 6.0, (before, worst)
    _, at_once, swap = run(False)
    assert swap.beside_s == 0 and swap.frame == at
    assert at_once < worst - 2.0, (at_once, worst)


# -- the metrics, the guard's boundaries, the wait for an error, the hand-over's margin ------

def _one_frame(rt, b, x, e, d=None, now=0.0):
    """Drive frame b on reference x, hand back its error e (and disturbance d): the drive."""
    rt.reference(b, x, 'sim')
    (got, u), = rt.step(now)
    assert got == b
    rt.error(b, e, 'sim')
    if d is not None:
        rt.disturbance(b, d, 'sim')
    rt.step(now)
    return u


def test_each_frames_metric_is_published_with_its_nr_as_its_disturbance_arrives(room):
    """With /anc/disturbance (the session default), the metric of frame b comes out as soon
    as both its error and its disturbance are in, carrying the frame's NR, 10 log10 of the
    disturbance power over the error power per mic."""
    sig = plant.make_signals(room, 'white', 30 * N, seed=21)
    rt = _runtime(room)
    pl = plant.Plant(room)
    for b in range(30):
        sl = slice(b * N, (b + 1) * N)
        rt.reference(b, sig.x[:, sl], 'sim')
        (_, u), = rt.step(0.0)
        e = pl.error(u, sig.d[:, sl], sig.eta[:, sl])
        rt.error(b, e, 'sim')
        assert rt.step(0.0) == []  # frame b closes; its metric waits for its disturbance
        rt.disturbance(b, sig.d[:, sl], 'sim')
        _, metrics_ = rt.drain()
        assert [m.frame for m in metrics_] == [b]
        want = 10 * np.log10(np.mean(sig.d[:, sl] ** 2, axis=1) / np.mean(e ** 2, axis=1))
        assert metrics_[0].nr_db is not None
        np.testing.assert_allclose(metrics_[0].nr_db, want, rtol=1e-9)


def test_the_fast_guard_trips_and_reports_the_excess_over_the_pre_control_level(room):
    """An error frame 40 dB above the disturbance level (guard_db 30) trips the guard at
    once, and the trip's reason states the excess in dB (10 log10 of the power ratio)."""
    rt = _runtime(room, cfg=ControllerConfig(L=64, mu=1e-9, normalized=False))
    x = np.ones((room.R, N))
    d = np.full((room.K, N), 0.1)  # power 0.01: far from 1, so a ratio is not a product
    for b in range(10):
        _one_frame(rt, b, x, d.copy(), d)
    assert rt.stats['guard_trips'] == 0
    _one_frame(rt, 10, x, 100 * d, d)  # 40 dB louder than the disturbance
    trips = [ev for ev in rt.events if isinstance(ev, GuardTrip)]
    assert [t.frame for t in trips] == [10]
    assert trips[0].reason.startswith('error power 40.0 dB above'), trips[0].reason


def test_one_silent_frame_gives_the_guard_its_level_without_the_disturbance_topic(room):
    """Without /anc/disturbance the pre-control level is that of the silent-drive frames,
    from the first one on: a controller whose second frame is 40 dB louder than the first
    (silent, zero weights) trips the guard on that frame."""
    rng = np.random.default_rng(22)
    rt = _runtime(room, publish_disturbance=False)
    e0 = 0.1 * rng.standard_normal((room.K, N))
    u0 = _one_frame(rt, 0, rng.standard_normal((room.R, N)), e0)
    assert not np.any(u0) and rt.zero_frames == 1
    u1 = _one_frame(rt, 1, rng.standard_normal((room.R, N)), 100 * e0)
    assert np.any(u1)  # the controller drives: not a silent frame
    assert [ev.frame for ev in rt.events if isinstance(ev, GuardTrip)] == [1]


def test_an_error_is_awaited_from_when_the_next_reference_is_there(room):
    """The runtime gives up on an error frame error_wait_s after the next frame is ready,
    not after the drive: a source that pauses between frames (its error comes with the next
    reference) loses no update."""
    rng = np.random.default_rng(23)
    rt = _runtime(room, error_wait_s=0.5)
    rt.reference(0, rng.standard_normal((room.R, N)), 'sim')
    assert [b for b, _ in rt.step(0.0)] == [0]
    assert rt.step(0.0) == []  # idle: nothing to drive, the error of frame 0 is awaited
    rt.reference(1, rng.standard_normal((room.R, N)), 'sim')  # 10 s later
    assert rt.step(10.0) == []  # frame 1 waits for the error of frame 0 ...
    assert rt.error(0, 0.01 * rng.standard_normal((room.K, N)), 'sim')  # ... which comes
    assert [b for b, _ in rt.step(10.1)] == [1]
    assert rt.stats['skipped_updates'] == 0 and rt.stats['adapted'] == 1


def test_a_controller_with_weights_plays_its_drive_from_the_first_frame(room):
    """Nothing is muted at the start of a session: the first drive is the controller's."""
    import copy
    rng = np.random.default_rng(24)
    ctrl = controllers.make('c_fxlms', ControllerConfig(L=64), room)
    ctrl.W[...] = 1e-3 * rng.standard_normal(ctrl.W.shape)
    twin = copy.deepcopy(ctrl)
    rt = runtime.ControllerRuntime(_session(room), ctrl, 10.0)
    x = rng.standard_normal((room.R, N))
    u = _one_frame(rt, 0, x, np.zeros((room.K, N)))
    want = twin.drive(x)
    assert np.any(want)
    np.testing.assert_allclose(u, want, rtol=0, atol=1e-12)


def test_errors_for_other_frames_than_the_one_in_flight_are_refused(room):
    """While frame b is in flight, an error for a later frame is rejected (not driven yet)
    and one for an earlier frame is a late frame; neither is taken for frame b."""
    rng = np.random.default_rng(25)
    rt = _runtime(room)
    x = rng.standard_normal((room.R, 3 * N))
    for b in range(2):
        _one_frame(rt, b, x[:, b * N:(b + 1) * N], 0.01 * np.ones((room.K, N)))
    rt.reference(2, x[:, 2 * N:], 'sim')
    assert [b for b, _ in rt.step(0.0)] == [2]
    assert not rt.error(3, np.zeros((room.K, N)), 'sim')
    assert [ev.reason for ev in rt.events if isinstance(ev, Rejected)] == \
        ['for a frame that was not driven yet']
    assert not rt.error(1, np.zeros((room.K, N)), 'sim')
    assert rt.stats['late_frames'] == 1 and rt.errors == {}
    assert rt.error(2, np.zeros((room.K, N)), 'sim')


def test_guard_config_accepts_the_ranges_its_errors_name():
    """guard_db 0 .. 200 dB and louder_db 0 .. 60 dB, both ends included."""
    for g, lo in ((0.0, 0.0), (200.0, 60.0)):
        runtime.GuardConfig(guard_db=g, louder_db=lo)
    with pytest.raises(ValueError, match='louder_db'):
        runtime.GuardConfig(louder_db=60.5)
    with pytest.raises(ValueError, match='guard_db'):
        runtime.GuardConfig(guard_db=200.5)


def test_a_diverging_controller_backs_off_max_backoffs_times_then_is_held(room):
    """Repeated trips halve the step max_backoffs times; the next repeated trip holds the
    drive muted."""
    sig = plant.make_signals(room, 'white', 40 * N, seed=26)
    rt = _runtime(room, cfg=ControllerConfig(L=64, mu=50.0),
                  guard=runtime.GuardConfig(guard_db=0.0, max_backoffs=2))
    lockstep(room, rt, sig, 40)
    kinds = [type(ev).__name__ for ev in rt.events if isinstance(ev, (BackOff, Hold))]
    assert kinds[:3] == ['BackOff', 'BackOff', 'Hold'], kinds
    assert rt.stats['back_offs'] == 2


class _Beside:
    """A stand-in controller beside the driver: its drive is ``own`` per frame."""

    def __init__(self, own):
        self.own = own

    def drive(self, x):
        return np.full((2, x.shape[1]), self.own)

    def adapt(self, e):
        pass

    def skip_adapt(self):
        pass


def _ready_at(room, worse_db):
    """The frame count at which a controller beside, whose virtual error is a steady
    ``worse_db`` above the cabin's, may take over (S_hat = I: e_v = e + its drive)."""
    S = np.zeros((2, 2, 1))
    S[0, 0, 0] = S[1, 1, 0] = 1.0
    a = 10 ** (worse_db / 20) - 1  # e = 1: e_v = 1 + a, (1 + a)^2 = worse_db above
    ho = runtime._HandOver(_Beside(a), S, set(), None, _session(room), 10.0)
    x, e = np.ones((1, N)), np.ones((2, N))
    for b in range(ho.max_frames + 1):
        ho.drive(b, x)
        ho.played(b, np.zeros((2, N)), 10.0)
        if ho.close(b, e):
            return b + 1, ho.min_frames
    raise AssertionError('never ready')


def test_a_hand_over_waits_while_the_controller_beside_is_worse_than_the_cabin(room):
    """request_swap: the controller beside takes over once its (virtual) error is as low as
    the cabin's, within a dB: 0.5 dB above is ready at the first check (after
    HANDOVER_MIN_S); 1.5 dB above is not, and takes over only at the next check, because it
    has stopped falling."""
    at, first = _ready_at(room, 0.5)
    assert at == first == int(np.ceil(1.0 * room.fs / N))
    at, first = _ready_at(room, 1.5)
    assert at == 2 * first


def test_a_swap_recorded_before_hand_overs_reads_as_a_plain_cold_swap():
    """A swap event of an older bag lacks the fields added since (resumed, mapped,
    beside_s): it reads back as what those controllers did, a cold start from zero weights
    with no time beside the outgoing controller."""
    old = {'event': 'swap', 'frame': '40', 'old': 'c_fxlms', 'new': 'inverse_fxlms',
           'mu': '0.1', 'warm': 'False', 'changed': 'algorithm'}
    ev = event_from_dict(old)
    assert ev == Swap(40, 'c_fxlms', 'inverse_fxlms', 0.1, False, 'algorithm')
    assert ev.resumed is False and ev.mapped is False and ev.beside_s == 0.0


@pytest.mark.parametrize('frame', [1, 4])
def test_small_frames_do_not_trip_the_guard_before_the_disturbance_arrives(room, frame):
    # The first samples of a session are silent at the mics (room's primary paths take 9
    # samples): a level taken per frame from them was near zero at frames of 1-4 samples
    # and every controller tripped the guard within its first frames (and backed off). The
    # level is a time average: a controller at its defaults, with a frame of latency, runs
    # untripped; a step that does diverge still trips it.
    ps = room.delayed(frame)
    sig = plant.make_signals(ps, 'white', 2000 * 4, seed=9)
    res, rt = engine.run_guarded(ps, 'c_fxlms', sig, ControllerConfig(), frame_size=frame)
    assert rt.stats['guard_trips'] == 0, rt.events[:3]
    np.testing.assert_allclose(rt.level(), np.mean(sig.d ** 2, axis=1), rtol=0.25)
    _, bad = engine.run_guarded(ps, 'c_fxlms', sig, ControllerConfig(mu=5.0),
                                frame_size=frame)
    assert bad.stats['guard_trips'] >= 1


def test_a_realtime_controller_behind_answers_the_oldest_frame_that_can_still_play(room):
    """Realtime, drives played io_latency // N = 2 frames after their reference's frame.
    The controller stalls for 7 frame periods (references and errors pile up); when it
    runs again it drops the frames whose drive could no longer play (counted, one
    Dropped event), answers the oldest one that can, and no drive it sends afterwards is
    late. Its session goes on controlling: the error after the stall is as low as before."""
    from anc_core.session import Dropped

    lat = 2
    ps = room
    cfg = ControllerConfig(L=64)
    session = SessionConfig.for_paths(ps.delayed(lat * N), N, mode='realtime',
                                      source='sim', io_latency=lat * N)
    rt = runtime.ControllerRuntime(session, controllers.make('c_fxlms', cfg,
                                                             ps.delayed(lat * N)),
                                   controllers.default_output_limit(ps))
    frames = 600
    sig = plant.make_signals(ps, 'tonal', frames * N, seed=4)  # (predictable: the loop's
    #                                                            latency leaves it controllable)
    pl = plant.Plant(ps)
    period = N / ps.fs
    drives, late, e_all = {}, [], np.zeros((ps.K, frames * N))
    stall = range(300, 307)
    for t in range(1, frames + 1):  # at the start of frame t: frame t - 1 plays
        j = t - 1
        u = drives.pop(j - lat, np.zeros((ps.K, N)))
        sl = slice(j * N, (j + 1) * N)
        e_all[:, sl] = pl.error(u, sig.d[:, sl], sig.eta[:, sl])
        rt.error(j, e_all[:, sl], 'sim')
        if t < frames:
            rt.reference(t, sig.x[:, t * N:(t + 1) * N], 'sim')
        if t == 1:
            rt.reference(0, sig.x[:, :N], 'sim')
        if t in stall:
            continue
        for b, ub in rt.step(t * period):
            if b + lat < t:  # its frame (b + lat) has already played
                late.append((b, t))
            drives[b] = ub
    events, _ = rt.drain()
    dropped = [ev for ev in events if isinstance(ev, Dropped)]
    assert not late
    # at frame 307 the newest reference is 307: frames up to 307 - 1 - 2 are dead; the
    # last driven before the stall was 299
    assert [(ev.frame, ev.frames) for ev in dropped] == [(300, 5)]
    assert rt.stats['dropped'] == 5
    before = np.mean(e_all[:, 250 * N:300 * N] ** 2)
    after = np.mean(e_all[:, 400 * N:450 * N] ** 2)
    d = np.mean(sig.d[:, 250 * N:450 * N] ** 2)
    assert 10 * np.log10(d / before) > 10  # (it was controlling)
    assert 10 * np.log10(after / before) < 1.0
