"""anc_controller as a managed node: silent unless active, brought up and down by its
lifecycle services, refusing what is not valid without dying."""

from __future__ import annotations

import contextlib
import re
import time

import numpy as np
import pytest

from anc_core import metrics

from .graph import CTRL, graph, json_lines, start, stop


@contextlib.contextmanager
def client():
    import rclpy

    from anc_bringup import lifecycle

    rclpy.init()
    node = rclpy.create_node('lifecycle_test')
    try:
        yield lifecycle.Client(node, lambda t: rclpy.spin_once(node, timeout_sec=t))
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def change_by_id(cl, target: str, tid: int) -> bool:
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState

    req = ChangeState.Request(transition=Transition(id=tid))
    return bool(cl._call(target, ChangeState, 'change_state', req, 10.0).success)


def _anc(*args):
    import subprocess
    import sys

    from .graph import env

    return subprocess.run([sys.executable, '-m', 'anc_core.cli', *args], env=env(),
                          capture_output=True, text=True, timeout=120)


def configure_once_announced(cl, timeout_s: float = 60.0):
    """``configure`` the controller, again until it has the simulator's /anc/config."""
    t_end = time.monotonic() + timeout_s
    while not cl.set('anc_controller', 'configure')[0]:
        assert time.monotonic() < t_end
        time.sleep(0.3)


def at_session_time(cl, seconds: float, timeout_s: float = 120.0):
    """Spin ``cl``'s node until the simulator's /clock has reached ``seconds``."""
    from rosgraph_msgs.msg import Clock

    from anc_bringup import qos

    now = [0.0]
    sub = cl.node.create_subscription(
        Clock, qos.CLOCK, lambda m: now.__setitem__(0, m.clock.sec + m.clock.nanosec * 1e-9),
        qos.FRAMES)
    t_end = time.monotonic() + timeout_s
    try:
        while now[0] < seconds:
            assert time.monotonic() < t_end, now
            cl.spin(0.02)
    finally:
        cl.node.destroy_subscription(sub)


def set_params(cl, target: str, **values) -> bool:
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    req = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg()
                                            for k, v in values.items()])
    res = cl._call(target, SetParameters, 'set_parameters', req, 10.0)
    return all(r.successful for r in res.results)


def test_invalid_transitions_and_a_configure_without_a_session_are_refused_alive():
    """No simulator: nothing on /anc/config. An id that is not valid from the state (rclpy
    alone would raise out of its executor), a label from the wrong state, an unknown
    label and a configure with no session are each answered success=False with a logged
    reason; the node answers on and its state is unchanged."""
    from lifecycle_msgs.msg import Transition

    proc = start(CTRL, 'anc_controller', {'autostart': False})
    try:
        with client() as cl:
            assert cl.get('anc_controller', 30.0) == 'unconfigured'
            assert not change_by_id(cl, 'anc_controller', 99)  # no such transition
            assert not change_by_id(cl, 'anc_controller', Transition.TRANSITION_ACTIVATE)
            ok, why = cl.set('anc_controller', 'activate')
            assert not ok and 'not valid from unconfigured' in why
            assert cl.get('anc_controller') == 'unconfigured'
            ok, _ = cl.set('anc_controller', 'configure')  # no /anc/config: no session
            assert not ok and cl.get('anc_controller') == 'unconfigured'
            labels = [t[0] for t in cl.transitions('anc_controller')]
            assert labels == ['configure', 'shutdown']
        # the same from the command line, as `ros2 lifecycle` would
        get = _anc('lifecycle', 'get', 'anc_controller')
        assert get.returncode == 0 and get.stdout.strip() == 'unconfigured', get
        lst = _anc('lifecycle', 'list', 'anc_controller')
        assert lst.returncode == 0 and lst.stdout.splitlines()[0].startswith('configure [1]')
        bad = _anc('lifecycle', 'set', 'anc_controller', 'activate')
        assert bad.returncode == 2 and 'not valid from unconfigured' in bad.stderr, bad
        assert proc.poll() is None  # alive
    finally:
        out = stop(proc)
    assert 'id 99 refused: not valid from unconfigured' in out
    assert re.search(r"id 3 refused: not valid from unconfigured; valid there: "
                     r"configure \(id 1\)", out)
    assert 'configure failed: no session: nothing on /anc/config' in out


def test_a_managed_controller_is_silent_until_active_fades_out_and_comes_back(tmp_path):
    """Lockstep, autostart off: the simulator waits for the first drive while the
    controller is unconfigured and while it is configured but not yet active; active, it
    drives from frame 0; deactivate fades to exactly zero within fade_frames + 1 frames
    (every frame answered with silence, no timeout) with no sample beyond the clip, and
    activate again is back within 1 dB of the NR it had (the weights were held)."""
    save = tmp_path / 's.npz'
    fade = 8
    with graph({'seconds': 150.0, 'seed': 7, 'save': str(save)},
               {'algorithm': 'c_fxlms', 'autostart': False, 'fade_frames': fade}) as (c, s):
        with client() as cl:
            assert cl.get('anc_controller', 30.0) == 'unconfigured'
            time.sleep(1.0)  # the simulator waits: no frame is played unconfigured
            configure_once_announced(cl)
            time.sleep(0.5)  # configured, not active: the session waits at frame 0
            assert cl.set('anc_controller', 'activate')[0]
            # the transitions at session times, whatever the machine's pace (lockstep)
            at_session_time(cl, 40.0)
            assert cl.set('anc_controller', 'deactivate')[0]
            # a parameter swap while inactive: taken (a warm rebuild), held until active
            assert set_params(cl, 'anc_controller', mu=0.1, normalized=True)
            at_session_time(cl, 52.0)
            assert cl.set('anc_controller', 'activate')[0]
        rc = s.wait(300)
        sim_out = s.stdout.read()
        ctrl_out = stop(c)
    assert rc == 0, sim_out
    rep = json_lines(sim_out, 'nr_db')[-1]
    assert rep['drive_timeouts'] == 0
    z = np.load(save)
    u, d, e = (z[k].astype(np.float64) for k in ('u', 'd', 'e'))
    N = 32
    fades = [(int(b), float(t), int(n)) for b, t, n in re.findall(
        r'fade at frame (\d+): target ([01]\.0), frames (\d+)', ctrl_out)]
    # the session starts with the first drive: configured but inactive, the controller
    # holds frame 0 (the simulator waits); active, it drives from frame 0, at once (no fade:
    # nothing had played), so the fades are the deactivation's and the re-activation's
    assert [(t, n) for _, t, n in fades] == [(0.0, fade), (1.0, fade)], fades
    off, on2 = fades[0][0], fades[1][0]
    assert 0 < off < on2
    assert np.any(u[:, :50 * N])  # controlling from the start
    zero_from = (off + fade + 1) * N  # faded to zero within fade_frames + 1 frames
    assert not np.any(u[:, zero_from:on2 * N])
    last = json_lines(ctrl_out, 'anc_controller')[-1]['anc_controller']
    assert last['mu'] == 0.1 and last['normalized'] is True  # the swap made while inactive
    limit = last['output_limit']
    assert np.max(np.abs(u)) <= limit
    # NR over 10 s before the deactivation against 10 s from 5 s after the re-activation
    # (white noise: a 5-s window's NR alone moves by about 1 dB)
    fs = 2000
    span = 10 * fs
    assert off * N >= span and on2 * N + fs * 5 + span <= d.shape[1], (off, on2)
    before = metrics.nr_db(d[:, off * N - span:off * N], e[:, off * N - span:off * N])
    a = on2 * N + 5 * fs
    after = metrics.nr_db(d[:, a:a + span], e[:, a:a + span])
    assert np.all(before > 15), before
    assert np.all(after > before - 1.0), (before, after)


@pytest.mark.parametrize('signal_name', ['SIGINT', 'SIGTERM'])
def test_a_signal_mutes_an_active_controller_before_it_exits(signal_name):
    """An autostarted (active) controller in a running session, stopped by a signal: it
    mutes first (no drive after it is answered with anything but silence) and says so in
    its report, and exits 0."""
    import signal

    with graph({'seconds': 0.0, 'seed': 7}, {'algorithm': 'c_fxlms'}) as (c, s):
        with client() as cl:
            t_end = time.monotonic() + 60
            while cl.get('anc_controller', 30.0) != 'active' and time.monotonic() < t_end:
                time.sleep(0.2)
        time.sleep(1.0)
        c.send_signal(getattr(signal, signal_name))
        c.wait(30)
        out = stop(c)
        stop(s)
    assert c.returncode == 0, out
    rep = json_lines(out, 'anc_controller')[-1]['anc_controller']
    assert rep['muted'] is True and rep['frames'] > 0


def test_realtime_an_inactive_controller_plays_silence_then_controls(tmp_path):
    """Realtime, autostart off: configured but inactive the controller answers every
    frame with silence (the simulator's clock runs, no drive timeout); activated, it
    controls: NR over the session's last second above 6 dB on white noise (at 60 s the
    realtime default reaches about 20 dB; here it has had a few seconds)."""
    save = tmp_path / 's.npz'
    with graph({'seconds': 14.0, 'mode': 'realtime', 'seed': 3, 'save': str(save)},
               {'algorithm': 'c_fxlms', 'autostart': False}) as (c, s):
        with client() as cl:
            assert cl.get('anc_controller', 30.0) == 'unconfigured'
            configure_once_announced(cl)
            time.sleep(3.0)  # inactive: the session runs in silence
            assert cl.set('anc_controller', 'activate')[0]
        rc = s.wait(120)
        sim_out = s.stdout.read()
        ctrl_out = stop(c)
    assert rc == 0, sim_out
    rep = json_lines(sim_out, 'nr_db')[-1]
    assert rep['drive_timeouts'] == 0, rep
    z = np.load(save)
    u, d, e = (z[k].astype(np.float64) for k in ('u', 'd', 'e'))
    on = [int(b) for b in re.findall(r'fade at frame (\d+): target 1\.0', ctrl_out)]
    assert len(on) == 1 and on[0] > 0, ctrl_out[-2000:]
    from anc_core.session import default_frame

    N = default_frame('realtime')
    assert not np.any(u[:, :on[0] * N])  # silence while inactive, from the first frame
    assert on[0] * N > 2 * 2000  # (it ran, inactive, for seconds)
    nr = metrics.nr_db(d[:, -2000:], e[:, -2000:])
    assert np.all(nr > 6), (nr, rep)


def _launch(*args, cwd):
    import subprocess
    import sys

    from .graph import env

    return subprocess.Popen([sys.executable, '-m', 'anc_core.cli', 'launch', *args], env=env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=cwd)


def test_launch_manual_waits_for_the_user_and_then_equals_autostart(tmp_path):
    """`anc launch --lifecycle manual`: the controller stays unconfigured and nothing plays
    until `configure` and `activate` come (here from a client, as `anc lifecycle set`
    sends them); the session then gives the autostarted session's NR (lockstep: within
    0.5 dB; it starts at the first drive either way)."""
    common = ['--seconds', '5']
    auto = _launch(*common, cwd=tmp_path)
    out_auto = auto.communicate(timeout=300)[0]
    assert auto.returncode == 0, out_auto
    manual = _launch(*common, '--lifecycle', 'manual', cwd=tmp_path)
    try:
        with client() as cl:
            assert cl.get('anc_controller', 60.0) == 'unconfigured'
            time.sleep(1.0)
            assert manual.poll() is None  # waiting, not failed
            configure_once_announced(cl)
            assert cl.set('anc_controller', 'activate')[0]
        out_manual = manual.communicate(timeout=300)[0]
    finally:
        if manual.poll() is None:
            stop(manual)
    assert manual.returncode == 0, out_manual
    assert 'left unconfigured' in out_manual
    nr_a = np.array(json_lines(out_auto, 'nr_db')[-1]['nr_db'])
    nr_m = np.array(json_lines(out_manual, 'nr_db')[-1]['nr_db'])
    assert np.all(nr_a > 10) and np.all(np.abs(nr_m - nr_a) <= 0.5), (nr_a, nr_m)


def test_a_failed_bring_up_stops_the_launch_and_names_the_node_and_why(tmp_path):
    """inverse_fxlms cannot decouple `room` behind a frame of 8 in realtime: its configure
    fails with the reason in the controller's log, and the launch stops with exit 6,
    naming the node and the transition; nothing was driven."""
    p = _launch('--mode', 'realtime', '--algorithm', 'inverse_fxlms', '--seconds', '5',
                '--ros-args', '-p', 'frame_size:=8', cwd=tmp_path)
    out = p.communicate(timeout=300)[0]
    assert p.returncode == 6, out
    # the launcher names the node, the transition and the node's own reason
    assert re.search(r'bring-up failed: anc_controller: configure failed: cannot build '
                     r'inverse_fxlms .*cannot decouple', out), out[-3000:]
    assert 'configure failed: cannot build inverse_fxlms' in out and 'cannot decouple' in out
    rep = json_lines(out, 'anc_controller')[-1]['anc_controller']
    assert rep['lifecycle'] == 'unconfigured' and rep['next_frame'] == 0


def test_diagnostics_follow_the_ros_conventions_with_the_frame_rate_and_the_state():
    """/diagnostics as diagnostic_updater and the aggregator expect: every status named
    `<node>: <task>` with a hardware_id; the frame rate of each node a frequency status, OK
    at fs / N in realtime (within 10 %); the controller's lifecycle state in its status."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    from anc_bringup import qos

    seen = []
    with graph({'seconds': 8.0, 'mode': 'realtime', 'seed': 3}, {'algorithm': 'c_fxlms'}) \
            as (c, s):
        rclpy.init()
        node = rclpy.create_node('diag_watch')
        node.create_subscription(DiagnosticArray, qos.DIAGNOSTICS,
                                 lambda m: seen.extend(m.status), qos.STATUS)
        try:
            while s.poll() is None:
                rclpy.spin_once(node, timeout_sec=0.1)
        finally:
            node.destroy_node()
            rclpy.try_shutdown()
        stop(c)
        assert s.returncode == 0, s.stdout.read()
    names = {st.name for st in seen}
    assert {'anc_sim: status', 'anc_sim: frame rate', 'anc_controller: status',
            'anc_controller: frame rate'} <= names, names
    assert all(re.fullmatch(r'anc_(sim|controller): [a-z ]+', n) for n in names), names
    assert all(st.hardware_id for st in seen)
    for who in ('anc_sim', 'anc_controller'):
        rates = [st for st in seen if st.name == f'{who}: frame rate']
        kv = [{v.key: v.value for v in st.values} for st in rates]
        running = [k for k in kv if int(k['Events since startup']) > 0]
        assert running and all(float(k['Target frequency (Hz)']) == pytest.approx(2000 / 6,
                                                                                    rel=1e-3)
                               for k in running)
        assert any(st.level == DiagnosticStatus.OK for st in rates), kv
    ctrl = [st for st in seen if st.name == 'anc_controller: status']
    assert any(st.message.startswith('active: ') for st in ctrl)
    assert all(st.level in (DiagnosticStatus.OK, DiagnosticStatus.WARN) for st in ctrl)
