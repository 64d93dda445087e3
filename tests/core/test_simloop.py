"""The simulator's session loops (anc_core.simloop) without DDS: a wire that carries the
frames to a controller runtime in this process, as the graph's topics do."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from anc_core import controllers, engine, metrics, runtime
from anc_core.session import SessionConfig
from anc_core.simloop import SimLoop, SimLoopConfig
from anc_core.simruntime import SimRuntime

CFG = SimLoopConfig(startup_timeout_s=0.3, drive_timeout_s=0.05, io_latency_frames=0,
                    clock_slip=True)


class Log:
    def __init__(self):
        self.lines = []

    def info(self, text):
        self.lines.append(('info', text))

    def warn(self, text):
        self.lines.append(('warn', text))

    def error(self, text):
        self.lines.append(('error', text))


class Wire:
    """The topics, in order, to a ControllerRuntime (``ctrl`` None: nobody listens).
    ``answer_until``: the controller stops answering after this frame."""

    def __init__(self, sim: SimRuntime, ctrl: runtime.ControllerRuntime | None,
                 answer_until: int = 10 ** 9):
        self.sim, self.ctrl, self.answer_until = sim, ctrl, answer_until
        self.queue, self.sent = [], []

    def send(self, what, frame, b):
        self.sent.append((what, b))
        self.queue.append((what, b, np.array(frame)))

    def clock(self, b):
        self.sent.append(('clock', b))

    def spin(self, timeout_s):
        src = self.sim.session.source
        while self.queue:
            what, b, a = self.queue.pop(0)
            if self.ctrl is None or b > self.answer_until:
                continue
            getattr(self.ctrl, what)(b, a, src)
            for bd, u in self.ctrl.step(0.0):
                self.sim.offer(bd, u, f'{src}/wire')

    def peers_ready(self):
        return self.ctrl is not None

    def controller_present(self):
        return self.ctrl is not None

    watched = False  # a subscriber on /anc/monitor
    blocks: list = []

    def monitored(self):
        return self.watched

    def monitor(self, block, b):
        self.sent.append(('monitor', b))
        self.blocks = [*self.blocks, (b, np.array(block))]

    def ended(self):
        self.sent.append(('ended', -1))


def _pair(ps, seconds=1.0, alg='c_fxlms', publish_disturbance=True):
    session = SessionConfig.for_paths(ps, 32, source='loop', seconds=seconds, seed=4,
                                      publish_disturbance=publish_disturbance)
    sim = SimRuntime(session, ps, keep_signals=True)
    rms = np.asarray(sim.session.reference_rms)
    ctrl = controllers.make(alg, controllers.ControllerConfig(),
                            controllers.ControllerContext(ps, reference_rms=rms))
    rt = runtime.ControllerRuntime(sim.session, ctrl,
                                   controllers.default_output_limit(ps, rms))
    return sim, rt


def test_the_lockstep_loop_is_the_offline_engine_and_puts_frames_on_the_wire_in_order(
        freefield, capsys):
    """The loop with a controller on its wire plays the same session, sample for sample,
    as the offline engine; per frame the wire carries error b, reference b + 1, then
    disturbance b and clock b + 1; the report is one JSON line with the counts."""
    sim, rt = _pair(freefield, seconds=1.0)
    wire = Wire(sim, rt)
    loop = SimLoop(sim, wire, CFG, Log())
    loop.run_lockstep()
    assert loop.exit_code == 0 and loop.done.is_set()
    res, _ = engine.run_guarded(freefield, 'c_fxlms', None, seconds=1.0, seed=4)
    got = sim.recorded()
    np.testing.assert_array_equal(got['e'], res.e)
    assert metrics.nr_db(got['d'], got['e']).min() > 3  # it controls
    n = sim.nframes
    assert wire.sent[:3] == [('reference', 0), ('clock', 0), ('error', 0)]
    assert wire.sent[3:7] == [('reference', 1), ('disturbance', 0), ('clock', 1), ('error', 1)]
    assert wire.sent[-3:] == [('error', n - 1), ('disturbance', n - 1), ('ended', -1)]
    rep = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rep['frames'] == n and rep['drive_timeouts'] == 0
    assert rep['nr_db'] == pytest.approx(list(sim.nr_db()), abs=1e-3)


def test_no_controller_ends_the_session_with_exit_3(freefield):
    sim, _ = _pair(freefield)
    log = Log()
    loop = SimLoop(sim, Wire(sim, None), CFG, log)
    loop.run_lockstep()
    assert loop.exit_code == 3 and sim.counts['frames'] == 0
    assert ('error', 'no controller on /anc/reference and /anc/drive') in log.lines


def test_a_controller_that_stops_answering_is_timed_out_then_declared_vanished(freefield):
    """Frames after the last answer play silence (drive timeouts); max_drive_timeouts in
    a row end the session with exit 4, reported and logged."""
    sim, rt = _pair(freefield)
    log = Log()
    loop = SimLoop(sim, Wire(sim, rt, answer_until=5), CFG, log)
    loop.run_lockstep()
    assert loop.exit_code == 4
    assert sim.counts['drive_timeouts'] == sim.max_timeouts
    assert sim.counts['frames'] == 6 + sim.max_timeouts - 1  # the timed-out ones played
    assert any(lvl == 'error' and 'vanished at frame' in t for lvl, t in log.lines)


def test_a_stop_ends_the_session_at_the_next_frame_with_its_report(freefield, capsys):
    sim, rt = _pair(freefield, seconds=2.0)
    wire = Wire(sim, rt)
    loop = SimLoop(sim, wire, CFG, Log())
    send = wire.send

    def stop_at_10(what, frame, b):
        send(what, frame, b)
        if what == 'error' and b == 10:
            loop.done.set()
    wire.send = stop_at_10
    loop.run_lockstep()
    assert loop.exit_code == 0 and sim.counts['frames'] == 11
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])['frames'] == 11
    assert wire.sent[-1] == ('ended', -1)


def test_realtime_plays_each_drive_a_frame_late_and_the_controller_models_that_frame(
        freefield):
    """Realtime at its default latency (one frame): the drive computed from frame b plays
    in frame b + 1. The session announces those N samples (io_latency), and the
    controller's model of the announced paths includes them, so the wall-clock session is
    the offline engine's lockstep session on the plant whose secondary paths are N samples
    later, with the exact model of that plant, sample for sample up to the first missed
    deadline."""
    import threading

    from anc_bringup import graphparams
    from anc_core import host

    N, seconds = 32, 1.0
    lat = graphparams.SIM['io_latency_frames'][0]
    assert lat == 1
    session = SessionConfig.for_paths(freefield, N, source='loop', seconds=seconds, seed=4,
                                      mode='realtime', io_latency=lat * N)
    sim = SimRuntime(session, freefield, keep_signals=True)
    p = {k: v[0] for k, v in graphparams.CONTROLLER.items()}
    h = host.ControllerHost({**p, 'secondary_model': 'paths'})
    h.start(sim.session)
    assert h.ps.Ls == freefield.Ls + N
    np.testing.assert_array_equal(h.ps.secondary[..., N:], freefield.secondary)
    while h.building is not None:  # the first controller lands before the clock starts
        h.collect()
    wire = Wire(sim, h.rt)
    loop = SimLoop(sim, wire, dataclasses.replace(CFG, io_latency_frames=lat,
                                                  print_report=False), Log())
    t = threading.Thread(target=loop.run_realtime)
    t.start()
    while not loop.done.is_set():
        wire.spin(0)
        loop.done.wait(0.0005)
    t.join()
    assert loop.exit_code == 0
    got = sim.recorded()
    late = freefield.delayed(N)
    res, _ = engine.run_guarded(late, 'c_fxlms', None, seconds=seconds, seed=4)
    n = (min(sim.missed) if sim.missed else sim.nframes) * N
    assert n >= sim.nframes * N // 2, sim.missed
    np.testing.assert_allclose(got['e'][:, :n], res.e[:, :n], rtol=1e-9, atol=1e-12)
    # and not the per-sample plant: without the frame the errors differ
    res0, _ = engine.run_guarded(freefield, 'c_fxlms', None, seconds=seconds, seed=4)
    assert not np.allclose(got['e'][:, :n], res0.e[:, :n], atol=1e-6)


@pytest.mark.parametrize('disturbance', [True, False])
def test_the_monitor_stream_carries_every_frame_once_as_played_off_the_critical_path(
        freefield, disturbance):
    """With a subscriber on /anc/monitor, blocks of at most monitor_frames frames carry e,
    d (when published) and u as the plant played them, every frame once, the last block
    partial; each block goes out after a reference, never between an error and the next
    reference; without a subscriber nothing is sent. (The wall clock stands still here:
    only full blocks go out before the last.)"""
    sim, rt = _pair(freefield, seconds=1.0, publish_disturbance=disturbance)
    wire = Wire(sim, rt)
    wire.watched = True
    loop = SimLoop(sim, wire, dataclasses.replace(CFG, monitor_frames=8), Log())
    loop.now = lambda: 0.0
    loop.run_lockstep()
    got, n, N = sim.recorded(), sim.nframes, sim.N
    firsts = [b for b, _ in wire.blocks]
    assert firsts == list(range(0, n, 8))
    block = np.hstack([a for _, a in wire.blocks])
    rows = [got['e'], got['d'], got['u']] if disturbance else [got['e'], got['u']]
    np.testing.assert_array_equal(block, np.vstack(rows))
    assert wire.blocks[-1][1].shape[1] == (n - firsts[-1]) * N
    for i, ev in enumerate(wire.sent[:-2]):
        if ev[0] == 'monitor':
            assert wire.sent[i - 1][0] in ('reference', 'disturbance'), wire.sent[i - 2:i + 1]
    quiet = Wire(*_pair(freefield, seconds=1.0))
    SimLoop(quiet.sim, quiet, dataclasses.replace(CFG, monitor_frames=8), Log()).run_lockstep()
    assert not quiet.blocks and ('monitor', 0) not in quiet.sent


def test_monitor_blocks_go_out_at_most_at_monitor_hz_of_wall_time_whatever_the_loop_speed(
        freefield):
    """A block goes out once it spans 1 / monitor_hz of wall time, so a view gets as many
    blocks per second from a fast lockstep loop as from a slow one; the frames are still
    all there, once each. A view that subscribes mid-session is asked for at most once
    per period, and gets the frames from then on."""
    for frames_per_period in (4, 8):  # (exact in binary)
        sim, rt = _pair(freefield, seconds=1.0)
        wire = Wire(sim, rt)
        wire.watched = True
        loop = SimLoop(sim, wire, dataclasses.replace(CFG, monitor_frames=4096,
                                                      monitor_hz=1.0), Log())
        # the wall clock of a loop that plays frames_per_period frames per second
        loop.now = lambda w=wire, f=frames_per_period: sum(
            e[0] == 'reference' for e in w.sent) / f
        loop.run_lockstep()
        sizes = [a.shape[1] // sim.N for _, a in wire.blocks]
        assert sum(sizes) == sim.nframes
        assert set(sizes[:-1]) == {frames_per_period}, sizes
    # watched from frame 20 on: asked at most once per period until then
    sim, rt = _pair(freefield, seconds=1.0)
    wire = Wire(sim, rt)
    asked = []

    def monitored():
        asked.append(len(wire.sent))
        return len([e for e in wire.sent if e[0] == 'error']) >= 20
    wire.monitored = monitored
    loop = SimLoop(sim, wire, dataclasses.replace(CFG, monitor_frames=4096, monitor_hz=1.0), Log())
    loop.now = lambda: sum(e[0] == 'reference' for e in wire.sent) / 4  # 4 frames/s
    loop.run_lockstep()
    first = wire.blocks[0][0]
    assert 20 <= first <= 24
    assert len(asked) <= 20 / 4 + 1 + len(wire.blocks)
    block = np.hstack([a for _, a in wire.blocks])
    got = sim.recorded()
    np.testing.assert_array_equal(block[:2], got['e'][:, first * sim.N:])
