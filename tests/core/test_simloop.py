"""The simulator's session loops (anc_core.simloop) without DDS: a wire that carries the
frames to a controller runtime in this process, as the graph's topics do."""

from __future__ import annotations

import json

import numpy as np
import pytest

from anc_core import controllers, engine, metrics, runtime
from anc_core.session import SessionConfig
from anc_core.simloop import SimLoop
from anc_core.simruntime import SimRuntime

CFG = {'startup_timeout_s': 0.3, 'drive_timeout_s': 0.05, 'io_latency_frames': 0,
       'clock_slip': True, 'publish_disturbance': True}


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

    def ended(self):
        self.sent.append(('ended', -1))


def _pair(ps, seconds=1.0, alg='c_fxlms'):
    session = SessionConfig.for_paths(ps, 32, source='loop', seconds=seconds, seed=4)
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
