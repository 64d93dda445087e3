"""The simulator's session without DDS: the same samples as the offline engine, drives
accepted by rule, and memory that does not grow with the session."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from anc_core import engine, metrics, pathsets, plant
from anc_core.controllers import ControllerConfig
from anc_core.session import SessionConfig
from anc_core.simruntime import SimRuntime


def session(ps, seconds=2.0, **kw):
    return SessionConfig.for_paths(ps, 32, seconds=seconds, source='S1', **kw)


@pytest.fixture(scope='module')
def room():
    return pathsets.builtin('room')


def lockstep(sim, ctrl_rt, frames):
    """The lockstep cycle the node runs, with the controller's runtime on the other side."""
    e_all = []
    for b in frames:
        x, d = sim.start(b)
        ctrl_rt.reference(b, x, 'S1')
        (_, u), = ctrl_rt.step(0.0)
        assert sim.offer(b, u, 'S1/C') == ''
        e = sim.finish(b, sim.take(b))
        ctrl_rt.error(b, e, 'S1')
        ctrl_rt.disturbance(b, d, 'S1')
        ctrl_rt.step(0.0)
        e_all.append(e)
    return np.hstack(e_all)


def test_a_session_equals_the_offline_guarded_run(room):
    from anc_core import controllers, runtime
    sim = SimRuntime(session(room, seconds=8.0), room, keep_signals=True)
    sig = plant.make_signals(room, 'white', sim.nframes * 32, 0, -40.0)
    cfg = ControllerConfig()
    res, _ = engine.run_guarded(room, 'c_fxlms', sig, cfg)

    def build(alg, c):
        return engine.make_controller(alg, room, c, sig.x)

    limit = controllers.default_output_limit(room, np.asarray(sim.session.reference_rms))
    rt = runtime.ControllerRuntime(sim.session, build('c_fxlms', cfg), limit,
                                   runtime.GuardConfig(), build=build)
    e = lockstep(sim, rt, sim.frames())
    np.testing.assert_array_equal(e, res.e)
    # a clean session: every frame played its drive, and nothing else is counted
    assert sim.counts == {'frames': sim.nframes, 'drive_timeouts': 0, 'deadline_misses': 0,
                          'malformed_drives': 0, 'late_drives': 0, 'rejected_drives': 0,
                          'clock_slips': 0}
    rec = sim.recorded()
    np.testing.assert_array_equal(rec['x'], sig.x)
    np.testing.assert_array_equal(rec['u'], res.u)
    # the running NR equals metrics.nr_db over the whole session, and it is attenuation
    np.testing.assert_allclose(sim.nr_db(), metrics.nr_db(res.d, res.e), rtol=1e-9)
    assert min(sim.nr_db()) > 10
    np.testing.assert_allclose(sim.session.reference_rms, np.sqrt(np.mean(sig.x ** 2, 1)))


def test_memory_does_not_grow_with_the_session(room):
    """Without save nothing per frame is kept; an endless session keeps one window."""
    sim = SimRuntime(session(room, seconds=0.0), room, keep_signals=True, window_s=1.0)
    for b in range(400):  # 6.4 s
        sim.start(b)
        sim.finish(b, sim.silence())
    assert len(sim.rec) == int(1.0 * room.fs / 32) == len(sim.frame_power)
    np.testing.assert_allclose(sim.nr_db(), 0.0, atol=0.01)  # no control: NR 0 dB
    assert sim.recorded()['e'].shape[1] == len(sim.rec) * 32
    sim = SimRuntime(session(room, seconds=3.0), room)
    assert sim.rec is None and sim.stream.block == sim.nframes * 32


def test_drive_acceptance_rules(room):
    sim = SimRuntime(session(room), room)
    u = np.zeros((room.K, 32))
    sim.start(5)
    assert 'not from this session' in sim.offer(5, u, 'OTHER/C')
    assert sim.offer(5, u, 'S1/C') == ''
    assert 'second drive' in sim.offer(5, u, 'S1/C')
    assert 'another controller' in sim.offer(6, u, 'S1/D')
    assert 'in flight' in sim.offer(5 + 64, u, 'S1/C')
    assert 'NaN' in sim.offer(6, u + np.nan, 'S1/C')
    assert 'magnitude' in sim.offer(6, u + 2 * sim.limit, 'S1/C')
    assert sim.counts['rejected_drives'] == 6
    assert sim.offer(4, u, 'S1/C') == ''  # an old drive is dropped (late) when 5 plays
    assert sim.take(5, late_counts=True) is not None and sim.counts['late_drives'] == 1
    assert sim.take(5) is None


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(-200, 400), st.sampled_from(['S1/C', 'S1/X', 'Z/C']),
                          st.sampled_from([0.0, 1.0, np.nan, 1e9])), max_size=30))
def test_hostile_drives_never_reach_the_plant(room, offers):
    """Whatever arrives, a frame plays either the controller's finite, bounded drive for
    that very frame or silence; the clock is never moved by what arrives."""
    sim = SimRuntime(session(room, seconds=0.5), room)
    it = iter(offers)
    for b in sim.frames():
        sim.start(b)
        for o in [next(it, None) for _ in range(2)]:
            if o is not None:
                fb, tok, v = o
                sim.offer(fb, np.full((room.K, 32), v), tok)
        sim.offer(b, np.full((room.K, 32), 0.5), 'S1/C')
        u = sim.take(b)
        if u is None:
            u = sim.silence()
        assert np.all(np.isfinite(u)) and np.max(np.abs(u)) <= sim.limit
        sim.finish(b, u)
        assert sim.in_flight == b
    assert sim.counts['frames'] == sim.nframes


def test_lockstep_ends_after_timeouts_in_a_row_and_realtime_counts_misses(room):
    sim = SimRuntime(session(room), room, max_timeouts=3)
    u = np.ones((room.K, 32)) * 0.1
    verdicts = []
    for b in range(6):
        sim.start(b)
        if b in (0, 2):
            sim.offer(b, u, 'S1/C')
        got, v = sim.lockstep_drive(b)
        verdicts.append(v)
        if v == 'vanished':
            break
        sim.finish(b, got)
    # a drive resets the count: frames 3, 4, 5 without one end the session at 5
    assert verdicts == ['', 'timeout', '', 'timeout', 'timeout', 'vanished']
    assert sim.counts['drive_timeouts'] == 4
    sim.start(6)
    assert sim.lockstep_drive(6, controller_gone=True) == (None, 'vanished')
    rt = SimRuntime(session(room), room)
    rt.start(0)
    rt.offer(0, u, 'S1/C')
    assert rt.realtime_drive(-1)[1] is False  # before the first frame: no miss
    got, missed = rt.realtime_drive(0)
    np.testing.assert_array_equal(got, u)
    assert not missed
    got, missed = rt.realtime_drive(1)
    assert missed and not got.any() and rt.counts['deadline_misses'] == 1 and rt.missed == [1]


def _virtual_realtime(room, slip, stalls, latency):
    """The node's realtime loop in virtual time: tick b wakes at its due time (later when
    the simulator stalls: ``stalls[b]`` seconds), plays frame b - 1 with the drives that
    have arrived, then publishes reference b; the controller's drive for frame b arrives
    ``latency(b)`` seconds after that reference."""
    from anc_core.simruntime import FrameClock
    sim = SimRuntime(session(room, seconds=4.0), room)
    period = 32 / room.fs
    clock = FrameClock(period, 0.0, slip=slip)
    u = np.full((room.K, 32), 0.01)
    sim.start(0)
    arrivals = [(latency(0), 0)]
    for b in sim.frames(1, extra=1):
        now = max(clock.due(b), 0.0) + stalls.get(b, 0.0)
        clock.woke(b, now)
        for t, j in [a for a in arrivals if a[0] <= now]:
            arrivals.remove((t, j))
            assert sim.offer(j, u, 'S1/C') == ''
        got, _ = sim.realtime_drive(b - 1)
        sim.finish(b - 1, got)
        if b < sim.nframes:
            sim.start(b)
            arrivals.append((now + latency(b), b))
    return sim.counts['deadline_misses'], clock


def test_a_late_simulator_slips_its_clock_and_a_late_controller_still_misses(room):
    """A stall of the simulator itself (30 ms, 100 ms) costs deadline misses on a strict
    clock, none on a slipping one; a controller whose drives come 20 ms late (more than a
    period) misses them on either clock."""
    stalls = {50: 0.030, 120: 0.100}
    fast = lambda b: 0.001  # noqa: E731
    strict, _ = _virtual_realtime(room, False, stalls, fast)
    slipped, clock = _virtual_realtime(room, True, stalls, fast)
    assert strict >= 2 and slipped == 0
    assert clock.slips == 2 and clock.slipped_s == pytest.approx(0.130, abs=0.001)
    late = lambda b: 0.020 if 80 <= b < 85 else 0.001  # noqa: E731
    for slip in (False, True):
        misses, clock = _virtual_realtime(room, slip, {}, late)
        assert misses == 5 and clock.slips == 0
    assert _virtual_realtime(room, True, {}, fast)[0] == 0


def test_the_frame_clock_slips_only_past_a_period():
    from anc_core.simruntime import FrameClock
    c = FrameClock(0.016, t0=100.0)
    assert c.woke(0, 100.010) is False and c.slips == 0  # late, within its period
    assert c.woke(1, 100.016 + 0.030) is True  # 30 ms late: the clock slips by that
    assert c.slips == 1 and c.slipped_s == pytest.approx(0.030)
    assert c.due(2) == pytest.approx(100.0 + 2 * 0.016 + 0.030)
    strict = FrameClock(0.016, t0=100.0, slip=False)
    assert strict.woke(1, 100.5) is False and strict.due(2) == pytest.approx(100.032)


def test_an_open_ended_session_reports_the_nr_of_its_last_frames(room):
    # seconds 0 (until stopped): no tail is known in advance; the running NR is that of
    # the last 10 % of the frames so far, from the ring of frame powers
    from anc_core import controllers, runtime
    sim = SimRuntime(session(room, seconds=0.0), room, keep_signals=True)
    cfg = ControllerConfig()

    def build(alg, c):
        return controllers.make(alg, c, room)

    limit = controllers.default_output_limit(room, np.asarray(sim.session.reference_rms))
    rt = runtime.ControllerRuntime(sim.session, build('c_fxlms', cfg), limit,
                                   runtime.GuardConfig(), build=build)
    frames = iter(sim.frames())
    lockstep(sim, rt, (next(frames) for _ in range(400)))
    rec = sim.recorded()
    want = metrics.nr_db(rec['d'], rec['e'])  # the last 10 % of the signals given
    assert np.all(want > 5)  # it controls: a report of 0 dB would be wrong
    np.testing.assert_allclose(sim.nr_db(), want, atol=0.05)


def test_eta_db_of_minus_200_is_no_background_noise(room):
    """README: eta_db -200 means none. The error of a silent frame is then exactly the
    disturbance; at -199 dB there is (a trace of) background noise."""
    for eta_db, none in ((-200.0, True), (-199.0, False)):
        sim = SimRuntime(session(room, seconds=0.5, eta_db=eta_db), room)
        for b in range(3):
            _, d = sim.start(b)
            e = sim.finish(b, sim.silence())
        assert np.array_equal(e, d) is none, eta_db


def test_the_default_drive_bound_is_100_times_the_controllers_clip(room):
    """README: max_drive 0 (the default) = 100 x the default output limit of the set. A
    drive at the clip a controller runs with is accepted; one 101 times louder is not."""
    from anc_core import controllers
    sim = SimRuntime(session(room), room)
    assert sim.limit == SimRuntime(session(room), room, max_drive=0.0).limit
    clip = controllers.default_output_limit(room, np.asarray(sim.session.reference_rms))
    u = np.full((room.K, 32), clip)
    sim.start(0)
    assert sim.offer(0, u, 'S1/C') == ''
    assert 'magnitude' in sim.offer(1, 101 * u, 'S1/C')
    assert SimRuntime(session(room), room, max_drive=2.0).limit == 2.0


def test_without_save_nothing_is_kept_of_given_or_endless_signals(room, tmp_path):
    """keep_signals False: neither a session on given signals (a bag rerun) nor an endless
    one keeps any frame; a save then holds no samples and starts after the last frame."""
    sig = plant.make_signals(room, 'white', 20 * 32, 0)
    for sim in (SimRuntime(session(room), room, signals=sig),
                SimRuntime(session(room, seconds=0.0), room)):
        for b in range(10):
            sim.start(b)
            sim.finish(b, sim.silence())
        assert sim.rec is None
        assert all(v.shape[1] == 0 for v in sim.recorded().values())
        sim.save(tmp_path / 's.npz')
        sim.close()
        saved = np.load(tmp_path / 's.npz')
        assert saved['x'].shape == (room.R, 0) and int(saved['first_sample']) == 10 * 32


def test_counters_start_at_zero_and_count_each_event(room):
    """A malformed drive frame and a realtime deadline miss at the very first frame
    (frame 0 is a frame like any other) are each counted once, from zero."""
    sim = SimRuntime(session(room), room)
    assert not any(sim.counts.values())
    sim.malformed()
    assert sim.counts['malformed_drives'] == 1
    sim.start(0)
    u, missed = sim.realtime_drive(0)  # no drive came for frame 0
    assert missed and not u.any()
    assert sim.counts['deadline_misses'] == 1 and sim.missed == [0]


def test_the_nr_of_a_session_is_over_its_last_10_percent_of_samples(room):
    """sim.nr_db() is metrics.nr_db of the whole session (its last 10 % of samples), also
    where that tail starts inside a frame (2 s at 2 kHz: sample 3600, frame 112.5)."""
    from anc_core import controllers, runtime
    sim = SimRuntime(session(room, seconds=2.0), room, keep_signals=True)
    assert sim.nframes * 32 * 0.9 % 32  # the tail starts mid-frame
    build = lambda alg, c: controllers.make(alg, c, room)  # noqa: E731
    limit = controllers.default_output_limit(room, np.asarray(sim.session.reference_rms))
    rt = runtime.ControllerRuntime(sim.session, build('c_fxlms', ControllerConfig()), limit,
                                   runtime.GuardConfig(), build=build)
    lockstep(sim, rt, sim.frames())
    rec = sim.recorded()
    np.testing.assert_allclose(sim.nr_db(), metrics.nr_db(rec['d'], rec['e']), rtol=1e-9)


def test_the_secondary_paths_change_at_the_frame_the_session_names(room):
    """secondary_change 'gain:6@0.5': the frames from the first one starting at or after
    0.5 s play the drives through the doubled paths, those before through the set's own."""
    sim = SimRuntime(session(room, seconds=1.0, secondary_change='gain:6@0.5'), room,
                     keep_signals=True)
    rng = np.random.default_rng(0)
    for b in sim.frames():
        sim.start(b)
        sim.finish(b, rng.standard_normal((room.K, 32)))
    r = sim.recorded()
    n0 = -(-int(0.5 * room.fs) // 32) * 32
    y = r['e'] - r['d'] - r['eta']
    S2 = plant.parse_secondary_change('gain:6@0', room).S
    np.testing.assert_allclose(y[:, :n0], plant.StreamingFIR(room.secondary)(r['u'])[:, :n0],
                               atol=1e-12)
    np.testing.assert_allclose(y[:, n0:], plant.StreamingFIR(S2)(r['u'])[:, n0:], atol=1e-12)


def test_the_report_keeps_the_first_20_deadline_missed_frames(room):
    """Every deadline miss is counted; the report lists the first 20 missed frames."""
    sim = SimRuntime(session(room), room)
    for j in range(25):
        sim.start(j)
        got, missed = sim.realtime_drive(j)
        assert missed and not got.any()
        sim.finish(j, got)
    assert sim.counts['deadline_misses'] == 25 and sim.missed == list(range(20))
