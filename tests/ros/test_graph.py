"""The ROS 2 graph: both nodes as processes (isolated DDS domain, localhost only)."""

import time

import numpy as np
import pytest

from anc_core import controllers, engine, metrics, pathsets, plant
from anc_core.controllers import ControllerConfig

from .graph import graph, json_lines, stop, wait_for_frames


def run_session(tmp_path, sim, ctrl, timeout=180):
    save = tmp_path / 'session.npz'
    with graph({**sim, 'save': str(save)}, ctrl) as (c, s):
        rc = s.wait(timeout)
        sim_out = s.stdout.read()
        ctrl_out = stop(c)
    assert rc == 0, sim_out
    return np.load(save), json_lines(sim_out, 'nr_db')[-1], json_lines(ctrl_out,
                                                                        'anc_controller')


def test_lockstep_c_fxlms_reduces_error_and_equals_offline_engine(tmp_path):
    z, rep, ctrl = run_session(tmp_path, {'seconds': 6.0, 'seed': 7},
                               {'algorithm': 'c_fxlms'})
    assert rep['drive_timeouts'] == 0 and rep['frames'] == 375
    # defaults: the normalized step, and the clip derived from the set and the level of
    # the reference that /anc/config announced
    st = ctrl[-1]['anc_controller']
    assert st['normalized'] is True
    level = np.sqrt(np.mean(z['x'].astype(np.float64) ** 2))
    assert st['output_limit'] == pytest.approx(
        controllers.default_output_limit(pathsets.builtin('room'), level), rel=1e-3)
    assert min(rep['nr_db']) > 15
    # the same session offline, frame size 32
    ps = pathsets.builtin('room')
    sig = plant.make_signals(ps, 'white', z['x'].shape[1], 7, -40.0)
    np.testing.assert_array_equal(sig.x, z['x'])
    res = engine.run(ps, 'c_fxlms', sig, ControllerConfig(), frame_size=32)
    rel = np.max(np.abs(z['e'] - res.e)) / np.sqrt(np.mean(res.e ** 2))
    assert rel < 1e-5, rel
    assert np.all(metrics.nr_db(z['d'], z['e']) > 15)


def test_runtime_swap_at_a_frame_boundary_and_invalid_swap_rejected(tmp_path):
    from anc_bringup import paramtool

    save = tmp_path / 's.npz'
    with graph({'seconds': 3000.0, 'save': str(save)}, {'algorithm': 'c_fxlms'}) as (c, s):
        assert wait_for_frames(50, timeout=180), 'the session did not start'
        good, reason = paramtool.set_('anc_controller', 'algorithm', 'no_such_algo')
        assert not good and 'valid ones are' in reason and 'dc_fxlms' in reason
        good, reason = paramtool.set_('anc_controller', 'mu', '-5')
        assert not good
        good, reason = paramtool.set_('anc_controller', 'algorithm', 'off')
        assert good, reason
        assert paramtool.get('anc_controller', 'algorithm') == 'off'
        assert wait_for_frames(60, timeout=60), 'no frames after the swap to off'
        sim_out = stop(s)
        ctrl = json_lines(stop(c), 'anc_controller')[-1]['anc_controller']
    assert save.exists(), sim_out
    z = np.load(save)
    u = z['u']
    N = 32
    silent = np.nonzero(np.any(u != 0, axis=0))[0]
    last_active = silent.max()
    first_zero = last_active + 1
    assert first_zero % N == 0, 'the swap must take effect at a frame boundary'
    assert first_zero < u.shape[1] - N, 'off must have been running for a while'
    assert np.all(u[:, first_zero:] == 0)
    # the start (- -> c_fxlms) and the swap to off; mu is refused by its range
    assert ctrl['swaps'] == 2 and ctrl['rejected_parameters'] >= 1
    assert f'swap at frame {first_zero // N}:' in ctrl['last_swap']


def test_guard_trips_on_unstable_mu_and_node_survives(tmp_path):
    z, rep, ctrl = run_session(tmp_path, {'seconds': 4.0},
                               {'algorithm': 'c_fxlms', 'mu': 0.5, 'guard_db': 10.0,
                                'output_limit': 2.0})
    stats = ctrl[-1]['anc_controller']
    assert stats['guard_trips'] > 0
    assert rep['drive_timeouts'] == 0 and rep['frames'] == 250
    assert np.all(np.abs(z['u']) <= 2.0 + 1e-6)
    assert np.all(np.isfinite(z['e']))
    # the offline engine runs the same runtime: the same trips, the same error
    from anc_core.runtime import GuardConfig
    ps = pathsets.builtin('room')
    sig = plant.make_signals(ps, 'white', z['x'].shape[1], 0, -40.0)
    res, rt = engine.run_guarded(ps, 'c_fxlms', sig, ControllerConfig(mu=0.5), frame_size=32,
                                 output_limit=2.0, guard=GuardConfig(guard_db=10.0))
    assert rt.stats['guard_trips'] == stats['guard_trips']
    assert rt.stats['back_offs'] == stats['back_offs']
    rel = np.max(np.abs(z['e'] - res.e)) / np.sqrt(np.mean(res.e ** 2))
    assert rel < 1e-4, rel


def test_malformed_frames_and_gaps_reported_and_survived():
    import json

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import Image
    from std_msgs.msg import String

    from anc_bringup import codec, qos

    from .graph import CTRL, start

    proc = start(CTRL, 'anc_controller', {'algorithm': 'dc_fxlms'})
    rclpy.init()
    node = rclpy.create_node('fake_sim')
    try:
        ps = pathsets.builtin('room')
        cfg = {'fs': 2000, 'K': 2, 'R': 1, 'N': 32, 'paths': 'room', 'paths_name': 'room',
               'paths_sha256': ps.digest(), 'scenario': '', 'mode': 'lockstep'}
        pub_cfg = node.create_publisher(String, qos.CONFIG, qos.CONFIG_QOS)
        pub_ref = node.create_publisher(Image, qos.REFERENCE, qos.FRAMES)
        pub_err = node.create_publisher(Image, qos.ERROR, qos.FRAMES)
        drives, diags = {}, []
        node.create_subscription(Image, qos.DRIVE, lambda m: drives.setdefault(
            codec.sample_index(m.header.stamp, 2000) // 32, codec.from_msg(m)), qos.FRAMES)
        events = []
        node.create_subscription(DiagnosticArray, qos.DIAGNOSTICS, lambda m: (diags.extend(
            st for st in m.status if st.name == 'anc_controller: status'), events.extend(
            st for st in m.status if st.name == 'anc_controller: event')), qos.STATUS)
        pub_cfg.publish(String(data=json.dumps(cfg)))

        def spin(sec):
            t = time.monotonic() + sec
            while time.monotonic() < t:
                rclpy.spin_once(node, timeout_sec=0.05)

        t_end = time.monotonic() + 60
        while time.monotonic() < t_end and not any(
                kv.key == 'state' and kv.value == 'running' for st in diags for kv in st.values):
            spin(0.1)
        spin(0.5)
        rng = np.random.default_rng(0)
        good = codec.to_msg(rng.standard_normal((1, 32)), 0, 2000)
        bad_enc = codec.to_msg(rng.standard_normal((1, 32)), 0, 2000)
        bad_enc.encoding = 'mono16'
        bad_shape = codec.to_msg(rng.standard_normal((3, 32)), 0, 2000)
        bad_nan = codec.to_msg(np.full((1, 32), np.nan), 0, 2000)
        for m in (bad_enc, bad_shape, bad_nan, good):
            pub_ref.publish(m)
        spin(1.0)
        assert 0 in drives
        pub_err.publish(codec.to_msg(0.1 * rng.standard_normal((2, 32)), 0, 2000))
        # frames 1 and 2 never come: a gap
        pub_ref.publish(codec.to_msg(rng.standard_normal((1, 32)), 3 * 32, 2000))
        spin(3.0)
        if 3 not in drives:
            print(stop(proc))
        assert 3 in drives and drives[3].shape == (2, 32)
        assert proc.poll() is None, 'the controller must survive malformed frames'
        vals = {kv.key: kv.value for kv in diags[-1].values}
        assert int(vals['rejected']) >= 3
        assert int(vals['gaps']) == 1 and 'gap at frame 1: missing 2' in ''.join(
            kv.value for st in events for kv in st.values if kv.key == 'event') + \
            ''.join(st.message for st in events)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        stop(proc)


def test_realtime_mode_plays_drives_a_frame_late_and_controls_with_few_misses(tmp_path):
    """Realtime at its defaults: the frame is the realtime default (the loop's latency
    budget), a drive plays in the frame after the one it was computed from (one frame of
    latency, announced, modelled by the controller). Where no deadline was missed the
    session is the offline engine's on the plant whose secondary paths are a frame later."""
    from anc_core.session import default_frame

    N = default_frame('realtime')
    # the comparison with the offline engine holds up to the first missed deadline: a
    # hiccup of this 2-core machine in the first 50 frames leaves too little to compare,
    # so such a session is run once more (a second one must give the 50 frames)
    for attempt in range(2):
        (tmp_path / str(attempt)).mkdir()
        z, rep, ctrl = run_session(tmp_path / str(attempt),
                                   {'seconds': 4.0, 'mode': 'realtime', 'seed': 3},
                                   {'algorithm': 'c_fxlms'})
        if min(rep['missed_frames'], default=rep['frames']) >= 50:
            break
    assert N < default_frame('lockstep')
    assert rep["frames"] == -(-4 * 2000 // N)  # the last frame may run past the end
    # wall-clock pacing: the session takes its own length
    assert 3.9 < rep['wall_s'] < 6.0
    # a loaded CI machine may miss the odd deadline; the bench asserts 0 over 60 s
    assert rep['deadline_misses'] <= 0.05 * rep['frames']
    ps = pathsets.builtin('room')
    sig = plant.make_signals(ps, 'white', z['x'].shape[1], 3, -40.0)
    np.testing.assert_array_equal(sig.x, z['x'])
    res = engine.run(ps.delayed(N), 'c_fxlms', sig, ControllerConfig(), frame_size=N)
    missed = rep['missed_frames']
    n = (min(missed) if missed else rep['frames']) * N
    assert n >= 50 * N, missed
    rel = np.max(np.abs(z['e'][:, :n] - res.e[:, :n])) / np.sqrt(np.mean(res.e[:, :n] ** 2))
    assert rel < 1e-5, rel
    # attenuation over the last second where the controller's drive played (a missed
    # deadline plays silence, and that frame is the disturbance: counted above)
    last = 2000 // N  # frames in the last second
    d, e, u = (z[k][:, -last * N:].reshape(z[k].shape[0], -1, N) for k in ('d', 'e', 'u'))
    played = np.any(u != 0, axis=(0, 2))
    assert played.sum() >= 0.9 * played.size
    nr = 10 * np.log10((d[:, played] ** 2).sum(axis=(1, 2))
                       / (e[:, played] ** 2).sum(axis=(1, 2)))
    assert min(nr) > 1, (nr, rep)


def test_until_stopped_session_streams_and_saves_on_sigint(tmp_path):
    save = tmp_path / 'endless.npz'
    with graph({'seconds': 0.0, 'save': str(save)}, {'algorithm': 'dc_fxlms'}) as (c, s):
        assert wait_for_frames(300, timeout=180), 'the session did not stream'
        assert s.poll() is None, 'seconds = 0 runs until stopped'
        stop(s)
        stop(c)
    z = np.load(save)
    n = z['e'].shape[1]
    assert n > 0 and n % 32 == 0
    # the stream: blocks of white noise from one generator (x, then eta, per block),
    # each normalized on its own, through the primary paths without a break
    from anc_core import noise
    ps = pathsets.builtin('room')
    rng = np.random.default_rng(0)
    xs = []
    blk = plant.block_samples(ps.fs)
    while sum(b.shape[1] for b in xs) < n:
        xs.append(noise.make('white', blk, ps.fs, rng))
        rng.standard_normal((2, blk))  # that block's background noise
    x = np.hstack(xs)[:, :n]
    np.testing.assert_array_equal(z['x'], x)
    np.testing.assert_array_equal(z['d'], plant.StreamingFIR(ps.primary)(x))


def test_lockstep_graph_carries_eight_channels_and_two_references(tmp_path):
    """cabin8-r2 through both nodes: frames of 8 error channels and 2 references, the
    same numbers as the offline engine, and a reduction at every one of the 8 seats' ears."""
    z, rep, ctrl = run_session(tmp_path, {'seconds': 6.0, 'seed': 3, 'paths': 'cabin8-r2'},
                               {'algorithm': 'c_fxlms'})
    assert rep['drive_timeouts'] == 0 and rep['frames'] == 375
    assert z['x'].shape == (2, 12_000) and z['e'].shape == (8, 12_000)
    assert z['u'].shape == (8, 12_000)
    assert ctrl[-1]['anc_controller']['model'].startswith('cabin8-r2')
    ps = pathsets.builtin('cabin8-r2')
    sig = plant.make_signals(ps, 'white', z['x'].shape[1], 3, -40.0)
    res = engine.run(ps, 'c_fxlms', sig, ControllerConfig(), frame_size=32)
    rel = np.max(np.abs(z['e'] - res.e)) / np.sqrt(np.mean(res.e ** 2))
    assert rel < 1e-5, rel
    assert len(rep['nr_db']) == 8 and min(rep['nr_db']) > 5  # (6 s: still converging)
