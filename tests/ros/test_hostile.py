"""The graph among hostile or dying neighbours: impostor frames, a second controller, a
killed controller or launcher, parameters typed by YAML, a session without
/anc/disturbance, a bad model_dir, and a swap that needs training."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np

from anc_core import metrics

from .graph import (
    CTRL,
    SIM,
    env,
    graph,
    json_lines,
    start,
    stop,
    wait_for_frames,
    wait_for_node,
)
from .test_graph import run_session


def _spin_node(name):
    import rclpy
    rclpy.init()
    return rclpy, rclpy.create_node(name)


def test_impostor_frames_are_rejected_and_change_nothing(tmp_path):
    from sensor_msgs.msg import Image

    from anc_bringup import codec, qos

    (tmp_path / 'a').mkdir()
    (tmp_path / 'b').mkdir()
    clean, _, _ = run_session(tmp_path / 'a', {'seconds': 30.0, 'seed': 3},
                              {'algorithm': 'c_fxlms'})
    save = tmp_path / 'b' / 's.npz'
    rclpy, node = _spin_node('impostor')
    pubs = {t: node.create_publisher(Image, t, qos.FRAMES)
            for t in (qos.REFERENCE, qos.ERROR, qos.DRIVE)}
    # It listens too, so that the simulator (min_subscribers 2) starts only once the
    # impostor is discovered: its frames then reach both nodes during the session.
    for t in (qos.REFERENCE, qos.ERROR, qos.DISTURBANCE, qos.DRIVE):
        node.create_subscription(Image, t, lambda m: None, qos.FRAMES)
    try:
        with graph({'seconds': 30.0, 'seed': 3, 'save': str(save), 'min_subscribers': 2,
                    'startup_timeout_s': 60.0}, {'algorithm': 'c_fxlms'}) as (c, s):
            rng = np.random.default_rng(0)
            t_end = time.monotonic() + 60
            sent = 0
            while s.poll() is None and time.monotonic() < t_end:
                # a future-stamped reference, drives and errors from another publisher
                b = 10_000 + sent
                pubs[qos.REFERENCE].publish(codec.to_msg(rng.standard_normal((1, 32)),
                                                         b * 32, 2000, 'reference'))
                pubs[qos.DRIVE].publish(codec.to_msg(rng.standard_normal((2, 32)),
                                                     (sent % 50) * 32, 2000, 'drive@evil'))
                pubs[qos.ERROR].publish(codec.to_msg(rng.standard_normal((2, 32)),
                                                     (sent % 50) * 32, 2000, 'error@evil'))
                sent += 1
                rclpy.spin_once(node, timeout_sec=0.0)
                time.sleep(0.01)  # about 300 foreign frames per second
            try:
                rc = s.wait(60)
            except subprocess.TimeoutExpired:
                s.kill()
                print('SIM', s.stdout.read()[-3000:], '\nCTRL', stop(c)[-3000:])
                raise
            assert rc == 0
            sim_out = s.stdout.read()
            ctrl = json_lines(stop(c), 'anc_controller')[-1]['anc_controller']
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    rep = json_lines(sim_out, 'nr_db')[-1]
    assert sent > 50
    assert rep['drive_timeouts'] == 0 and rep['frames'] == 1875
    # The simulator refused the foreign drives; the controller refuses the foreign frames
    # it has discovered by then (discovery is pairwise: tests/core/test_runtime.py checks
    # every rejection rule without DDS).
    assert rep['rejected_drives'] > 0 and ctrl['adapted'] == 1875
    z = np.load(save)
    nr_clean = metrics.nr_db(clean['d'], clean['e'])
    nr = metrics.nr_db(z['d'], z['e'])
    assert np.all(np.abs(nr - nr_clean) < 1.0), (nr, nr_clean)


def test_a_second_controller_is_rejected_by_the_simulator(tmp_path):
    save = tmp_path / 's.npz'
    second = start(CTRL, 'anc_controller', {'algorithm': 'dc_fxlms'},
                   cmd=[sys.executable, '-m', CTRL, '--ros-args', '-r',
                        '__node:=anc_controller_2'])
    try:
        assert wait_for_node('anc_controller_2', 60)  # up before the session starts
        # An open-ended session stopped after thousands of frames and at least 10 s: at
        # 20-60x real time a fixed 30-s one, or 4000 frames alone, can end before DDS
        # discovery brings the second controller in.
        with graph({'seconds': 3000.0, 'seed': 3, 'save': str(save)},
                   {'algorithm': 'c_fxlms'}) as (c, s):
            assert wait_for_frames(50, timeout=180), 'the session did not start'
            t0 = time.monotonic()
            assert wait_for_frames(4000, timeout=180)
            time.sleep(max(0.0, 10.0 - (time.monotonic() - t0)))
            sim_out = stop(s)
            stop(c)
    finally:
        stop(second)
    rep = json_lines(sim_out, 'nr_db')[-1]
    z = np.load(save)
    assert rep['rejected_drives'] > 100  # every frame of one of the two
    assert rep['drive_timeouts'] == 0
    assert np.all(metrics.nr_db(z['d'], z['e']) > 15)


def test_a_killed_controller_ends_the_session():
    with graph({'seconds': 3000.0, 'drive_timeout_s': 1.0}, {'algorithm': 'c_fxlms'}) as (c, s):
        assert wait_for_frames(50, timeout=180), 'the session did not start'
        assert s.poll() is None
        c.kill()
        c.wait()
        t0 = time.monotonic()
        rc = s.wait(30)
        took = time.monotonic() - t0
        out = s.stdout.read()
    assert rc == 4, out[-2000:]
    assert took < 10, took  # 3 drive timeouts of 1 s, not a 5-s wait per frame
    assert 'controller vanished' in out


def test_a_killed_launcher_takes_its_nodes_with_it(tmp_path):
    # TMPDIR: the params file a killed launcher cannot remove stays in the test's folder
    launch = subprocess.Popen([sys.executable, '-m', 'anc_core.cli', 'launch', '--seconds',
                               '3000'], env={**env(), 'TMPDIR': str(tmp_path)},
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    try:
        assert wait_for_node('anc_sim', 120) and wait_for_node('anc_controller', 120)
        kids = subprocess.run(['pgrep', '-P', str(launch.pid)], capture_output=True,
                              text=True).stdout.split()
        assert len(kids) == 2, kids
        launch.kill()
        launch.wait()
        t_end = time.monotonic() + 15
        alive = kids
        while alive and time.monotonic() < t_end:
            time.sleep(0.2)
            alive = [k for k in alive if os.path.exists(f'/proc/{k}') and
                     'Z' not in open(f'/proc/{k}/stat').read().split()[2]]
        assert not alive, f'nodes still running after the launcher died: {alive}'
    finally:
        if launch.poll() is None:
            launch.kill()
        os.killpg(launch.pid, signal.SIGKILL) if _group_alive(launch.pid) else None


def _group_alive(pgid):
    try:
        os.killpg(pgid, 0)
        return True
    except OSError:
        return False


def test_yaml_typed_parameters_from_the_command_line(tmp_path):
    save = tmp_path / 's.npz'
    c = subprocess.Popen([sys.executable, '-m', CTRL, '--ros-args', '-p', 'algorithm:=off'],
                         env=env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    s = subprocess.Popen([sys.executable, '-m', SIM, '--ros-args', '-p', 'seconds:=2',
                          '-p', f'save:={save}'], env=env(), stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    try:
        assert s.wait(120) == 0, s.stdout.read()
        ctrl = json_lines(stop(c), 'anc_controller')[-1]['anc_controller']
    finally:
        for p in (c, s):
            if p.poll() is None:
                p.kill()
                p.wait()
    assert ctrl['algorithm'] == 'off'
    z = np.load(save)
    assert z['e'].shape[1] == 4000 and not np.any(z['u'])


def test_a_session_without_the_disturbance_topic(tmp_path):
    z, rep, ctrl = run_session(tmp_path, {'seconds': 4.0, 'publish_disturbance': False},
                               {'algorithm': 'c_fxlms'})
    assert rep['drive_timeouts'] == 0
    assert np.all(metrics.nr_db(z['d'], z['e']) > 15)  # the controller never needed d


def test_a_bad_model_dir_stops_the_node(tmp_path):
    p = start(CTRL, 'anc_controller', {'algorithm': 'decnet_lms',
                                       'model_dir': str(tmp_path / 'nope')})
    rc = p.wait(60)
    out = p.stdout.read()
    assert rc == 2, out
    assert 'no DecNet or Deep MANC checkpoint' in out and 'anc train decnet' in out


def test_a_swap_that_trains_does_not_stall_the_session(tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray

    from anc_bringup import paramtool, qos

    e = env()
    e['ANC_CACHE_DIR'] = str(tmp_path / 'empty-cache')  # DecNet must be trained
    c = subprocess.Popen([sys.executable, '-m', CTRL], env=e, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    save = tmp_path / 's.npz'
    s = subprocess.Popen([sys.executable, '-m', SIM, '--ros-args', '-p', 'seconds:=3000.0',
                          '-p', 'drive_timeout_s:=2.0', '-p', f'save:={save}'], env=e,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        # the session runs (reference frames flow) before the swap is asked for
        assert wait_for_frames(100, timeout=180, topic='/anc/reference')
        t0 = time.monotonic()
        ok, reason = paramtool.set_('anc_controller', 'algorithm', 'decnet_lms')
        answered = time.monotonic() - t0
        assert ok, reason
        rclpy, node = _spin_node('swap_watch')
        swaps = []
        node.create_subscription(DiagnosticArray, qos.DIAGNOSTICS, lambda m: swaps.extend(
            {kv.key: kv.value for kv in st.values} for st in m.status
            if st.name == 'anc_controller: event'), qos.STATUS)
        try:
            t_end = time.monotonic() + 180
            while time.monotonic() < t_end and not any(
                    sw.get('event') == 'swap' and sw.get('new') == 'decnet_lms'
                    for sw in swaps):
                rclpy.spin_once(node, timeout_sec=0.2)
        finally:
            node.destroy_node()
            rclpy.try_shutdown()
        assert wait_for_frames(60, timeout=60), 'no frames after the swap'
        s.send_signal(signal.SIGINT)
        s.wait(30)
        sim_out = s.stdout.read()
        ctrl_out = stop(c)
    finally:
        for p in (c, s):
            if p.poll() is None:
                p.kill()
                p.wait()
    assert answered < 5.0  # validated at once; the model is trained in a worker
    assert any(sw.get('new') == 'decnet_lms' for sw in swaps), ctrl_out[-3000:]
    # the model trained in a process of its own: the controller never held torch (which
    # alone takes it past 400 MB)
    summary = json_lines(ctrl_out, 'anc_controller')[-1]['anc_controller']
    assert summary['algorithm'] == 'decnet_lms' and summary['peak_rss_mb'] < 300, summary
    # SIGINT ends the session at the next frame: its report, then its save file
    reports = json_lines(sim_out, 'nr_db')
    assert save.exists() and reports, sim_out[-3000:]
    counts = json.loads(str(np.load(save)['counts']))
    assert counts == {k: reports[-1][k] for k in counts}
    assert counts['drive_timeouts'] == 0, sim_out[-2000:]
    assert counts['frames'] > 1000


def test_enabled_false_keeps_the_cabin_quiet_of_drives(tmp_path):
    z, rep, ctrl = run_session(tmp_path, {'seconds': 2.0}, {'algorithm': 'c_fxlms',
                                                             'enabled': False})
    assert rep['drive_timeouts'] == 0
    assert not np.any(z['u'])  # faded out from the start, and holding
    assert ctrl[-1]['anc_controller']['adapted'] == 0


def test_a_killed_recorder_leaves_the_session_running(tmp_path):
    """SIGKILL of anc_record under anc launch: the session goes on to its end (the
    simulator's report), the launcher exits 5 (recording lost), repair recovers the bag."""
    bag = tmp_path / 'bag'
    launch = subprocess.Popen([sys.executable, '-m', 'anc_core.cli', 'launch', '--seconds',
                               '120', '--algorithm', 'c_fxlms', '--record', str(bag)],
                              env=env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True, start_new_session=True)
    try:
        rec = None
        t_end = time.monotonic() + 60
        while rec is None and time.monotonic() < t_end:
            for k in subprocess.run(['pgrep', '-P', str(launch.pid)], capture_output=True,
                                    text=True).stdout.split():
                try:
                    if 'recorder' in open(f'/proc/{k}/cmdline').read():
                        rec = int(k)
                except OSError:
                    pass
            time.sleep(0.2)
        assert rec is not None
        def size():  # the session has started once chunks reach the disk
            return sum(f.stat().st_size for f in bag.glob('*.mcap'))
        while size() < 150_000 and time.monotonic() < t_end:
            time.sleep(0.05)
        os.kill(rec, signal.SIGKILL)
        out, _ = launch.communicate(timeout=240)
    finally:
        if launch.poll() is None:
            os.killpg(launch.pid, signal.SIGKILL)
            launch.wait()
    assert launch.returncode == 5, out[-2000:]
    assert 'goes on unrecorded' in out and 'Traceback' not in out
    reports = [j for j in json_lines(out) if 'nr_db' in j]
    assert reports and reports[-1]['frames'] == 120 * 2000 // 32
    from anc_core import cli
    assert cli.main(['bag', 'repair', str(bag)]) == 0
