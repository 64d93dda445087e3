"""The audio node and the JACK plant through a real JACK server (jackd, dummy backend,
a server name of this test's own): a short session end to end, and bad set-ups refused
with the thing that is wrong named. ``make test`` installs jackd2 when it is missing."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from anc_audio import jackio

BIN = pathlib.Path(sys.executable).parent


def run(exe, *args, timeout=180, **kw):
    env = {**os.environ, 'PYTHONUNBUFFERED': '1'}
    return subprocess.run([str(BIN / exe), *map(str, args)], env=env, capture_output=True,
                          text=True, timeout=timeout, stdin=subprocess.DEVNULL, **kw)


@pytest.fixture
def server(request):
    name = f'anc-test-{os.getpid()}'
    proc = jackio.start_dummy(name, 48000, getattr(request, 'param', 256))
    try:
        yield name
    finally:
        jackio.stop(proc)
        assert proc.poll() is not None


def report(p) -> dict:
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith('{"nr_db"')]
    assert p.returncode == 0 and lines, (p.returncode, p.stdout[-2000:], p.stderr[-3000:])
    return json.loads(lines[-1])


def test_a_session_on_jack_identifies_its_loop_and_reduces_the_plants_tone():
    """anc launch --io jack --jack-server dummy: the server, the cabin and the audio node
    started and stopped; the controller's identified paths start later than the cabin's
    true ones by the loop's stated latency (a period's slack either way), and c_fxlms on
    them reduces the tone the cabin plays (its NR, from its truth)."""
    p = run('anc', 'launch', '--io', 'jack', '--jack-server', 'dummy', '--paths', 'freefield',
            '--noise', 'tonal', '--algorithm', 'c_fxlms', '--seconds', 11,
            '--identify-seconds', 3, '--period', 1024)
    r = report(p)
    assert set(r) >= {'nr_db', 'xruns', 'late_drives', 'loop_latency_samples'}
    budget = r['latency_budget']
    assert budget['frame'] == 32 and r['loop_latency_samples'] == budget['total']
    # the Python side answers each block within a period; at 1024 samples (21 ms) it
    # misses some (the identification's solves and a build beside it: 2-11 % here under
    # the test suite's load): each one is a cycle of silence, counted
    assert 0 <= r['late_drives'] <= 0.25 * r['cycles'], r
    extra = np.asarray(r['identified_onset']) - np.asarray(r['secondary_onset'])
    direct = np.diag(extra)  # the loudspeaker before each mic: the strong paths
    # An xrun or a late answer is a glitch in the cabin's signals (docs/audio.md): the
    # identification and the NR are held to physics on a session with few;
    # the same physics is checked without JACK, deterministically, in tests/core/test_audio.
    if r['xruns'] <= 5 and r['late_drives'] <= 0.15 * r['cycles']:
        assert np.all(direct >= budget['frame']), (extra, r)  # causal: a frame at least
        assert np.all(direct <= budget['total'] + r['plant_latency'] + 2), (extra, r)
        # offline the tone goes down by 40 dB; each xrun costs some of it
        assert min(r['nr_db']) > 3.0, r
    else:
        assert r['nr_db'] is not None and len(r['nr_db']) == 2, r
    assert 'NR per mic (the plant)' in p.stderr and 'loop latency' in p.stderr
    left = subprocess.run(['pgrep', '-af', 'jackd --no-realtime -n anc-[0-9]'],
                          capture_output=True, text=True)
    assert left.returncode == 1, left.stdout  # the server it started is stopped


def test_a_missing_port_or_server_is_named(server):
    p = run('anc_audio', '--ros-args', '-p', f'server:={server}', '-p',
            'playback_to:=["nowhere:in_1", "nowhere:in_2"]', timeout=120)
    assert p.returncode == 2 and "no JACK port 'nowhere:in_1'" in p.stderr, p.stderr[-2000:]
    assert 'Traceback' not in p.stderr
    p = run('anc_audio', '--ros-args', '-p', 'server:=no-such-server', timeout=120)
    assert p.returncode == 2 and "no JACK server 'no-such-server'" in p.stderr, p.stderr
    p = run('anc_jack_plant', '--server', 'no-such-server', '--seconds', 1, timeout=60)
    assert p.returncode == 2 and "no JACK server 'no-such-server'" in p.stderr, p.stderr
    p = run('anc', 'launch', '--io', 'jack', '--jack-server', 'no-such-server', timeout=60)
    assert p.returncode == 2 and "no JACK server 'no-such-server' is running" in p.stderr


def test_the_cabin_alone_plays_its_noise_and_reports_no_reduction(server):
    """With nothing at its loudspeakers, the error is the disturbance, and no NR is claimed
    (the loudspeakers never played); each second's NR is 0 dB."""
    p = run('anc_jack_plant', '--server', server, '--paths', 'room', '--seconds', 2, timeout=60)
    assert p.returncode == 0, p.stderr[-2000:]
    r = json.loads(p.stdout.splitlines()[-1])['anc_jack_plant']
    assert r['seconds'] == pytest.approx(2.0, abs=0.02) and r['errors'] == []
    assert r['nr_db'] is None and np.allclose(r['nr_db_by_second'], 0.0, atol=0.01)


@pytest.mark.parametrize('server', [1024], indirect=True)  # a period with few xruns here
def test_split_mode_survives_a_killed_controller_in_silence_and_a_new_one_takes_over(server):
    """mode split: the audio node moves frames, anc_controller computes the drives over
    DDS. SIGKILL of the controller: the cabin's loudspeakers fall silent within the loop's
    stated latency and two frames of the kill (the drives already on their way, then a
    one-frame fade); the audio node goes on, and a controller started afterwards
    identifies the loop again and takes over (the speakers play again, the tone goes
    down)."""
    import signal
    import threading
    import time

    from anc_bringup.launcher import stop

    # a DDS domain of this test's own: no controller left by another test can take over
    domain = (int(os.environ['ROS_DOMAIN_ID']) + 50) % 101 + 1
    env = {**os.environ, 'PYTHONUNBUFFERED': '1', 'ROS_DOMAIN_ID': str(domain)}

    def start(exe, *args):
        return subprocess.Popen([str(BIN / exe), *map(str, args)], env=env, text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                stdin=subprocess.DEVNULL)

    cab = start('anc_jack_plant', '--server', server, '--paths', 'freefield', '--noise', 'tonal',
                '--seconds', 0)
    assert 'anc_jack_plant_ready' in cab.stdout.readline()
    ports = json.dumps(['anc_jack_plant:ref_1', 'anc_jack_plant:mic_1', 'anc_jack_plant:mic_2'])
    # two periods for the round trip: its tail on this VM reaches 30-65 ms (docs/audio.md)
    node = start('anc_audio', '--ros-args', '-p', f'server:={server}', '-p', 'mode:=split',
                 '-p', 'round_trip_ms:=40.0',
                 '-p', f'capture_from:={ports}',
                 '-p', 'playback_to:=["anc_jack_plant:spk_1", "anc_jack_plant:spk_2"]')
    ctl = [start('anc_controller', '--ros-args', '-p', 'secondary_model:=identify',
                 '-p', 'identify_seconds:=3.0')]
    log: list[str] = []
    threading.Thread(target=lambda: log.extend(iter(ctl[0].stderr.readline, '')),
                     daemon=True).start()
    try:
        # the first controller has identified the loop and drives on it (its swap onto
        # the measured model is logged), then a few seconds of control
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end and not any(
                'swap at frame' in ln and 'changed secondary_model' in ln for ln in log):
            assert ctl[0].poll() is None, ''.join(log)[-2000:]
            time.sleep(0.2)
        assert any('changed secondary_model' in ln for ln in log), ''.join(log)[-2000:]
        time.sleep(3)
        assert node.poll() is None and ctl[0].poll() is None, ''.join(log)[-3000:]
        ctl[0].send_signal(signal.SIGKILL)
        killed = time.time()
        ctl[0].wait(10)
        time.sleep(2)
        assert node.poll() is None, node.stderr.read()[-2000:]
        ctl.append(start('anc_controller', '--ros-args', '-p', 'secondary_model:=identify',
                         '-p', 'identify_seconds:=3.0'))
        time.sleep(11)
        assert node.poll() is None and ctl[1].poll() is None
    finally:
        for p in ctl:
            stop(p, 15, signal.SIGINT)
        stop(node, 15, signal.SIGINT)
        stop(cab, 15, signal.SIGTERM)
    out_node, err_node = node.communicate()
    out_cab, _ = cab.communicate()
    out_ctl, _ = ctl[1].communicate()
    rn = json.loads([ln for ln in out_node.splitlines() if ln.startswith('{"anc_audio"')][-1]
                    )['anc_audio']
    rc = json.loads(out_cab.splitlines()[-1])['anc_jack_plant']
    assert node.returncode == 0 and rn['errors'] == [], err_node[-2000:]
    budget = rn['latency_budget']
    assert rn['mode'] == 'split' and budget['round_trip'] >= 80  # 2 periods of 1024
    assert rn['missed_drives'] > 0  # the killed controller's frames
    # silent after the kill, within the stated latency, two frames and two periods of it
    after = [t - killed for t, _ in rc['silences'] if t > killed - 0.5]
    fs, per = 2000, rn['period'] / rn['rate']
    bound = (budget['total'] + 2 * 32) / fs + 2 * per + 0.05
    assert after and -0.5 < after[0] <= bound, (after, bound, rc['silences'], rn)
    # the second controller took over (the gate let it in): its drives played again
    rc2 = json.loads([ln for ln in out_ctl.splitlines()
                      if ln.startswith('{"anc_controller"')][-1])['anc_controller']
    assert rc2['frames'] > 0 and rc2['algorithm'] == 'c_fxlms'
    assert rn['controllers'] == 2, (rn, rc['nr_db_by_second'])
    quiet = [n for t, n in rc['silences'] if t > killed - 0.5][0]
    assert rc['driven'][1] > quiet + 2 * fs, (rc['driven'], quiet)  # seconds of it
    # and the tone went down again, on a session that JACK ran clean (xruns are glitches
    # in the cabin's signals; late drives play as missing frames)
    last = rc['nr_db_by_second'][-4:]
    if rn['xruns'] <= 5 and rn['missed_drives'] < 0.2 * rn['frames']:
        assert min(last) > 3.0, (rc['nr_db_by_second'], rn)
    print(json.dumps({'split': rn, 'cabin_nr_by_second': rc['nr_db_by_second'],
                      'silent_after_kill_s': after[0], 'bound_s': bound}))


def test_the_ring_client_moves_blocks_in_order_on_a_fixed_timeline(server):
    """jackio.Ring, the C process cycle under both JACK clients: blocks come in order with
    their cycle numbers; a block written for cycle c plays in cycle c (an impulse looped
    through a second client comes back at a whole number of periods, the same every
    time); a block for a cycle that has run is refused, as is one more than a ring ahead;
    a reader that stalls past the ring loses the blocks in between (counted), and
    ``serve`` fills them with silence and goes on in time."""
    import threading
    import time

    src = jackio.Ring('src', server, ['in_1'], ['out_1'], slots=16)
    echo = jackio.Ring('echo', server, ['in_1'], ['out_1'], slots=16)
    done = threading.Event()
    echoed = threading.Thread(target=jackio.serve, args=(echo, lambda x: x, done),
                              daemon=True)
    try:
        P = src.blocksize
        src.activate()
        echo.activate()
        src.connect([('src:out_1', 'echo:in_1'), ('echo:out_1', 'src:in_1')])
        with pytest.raises(jackio.JackError, match="no JACK port 'nowhere:in'"):
            src.connect([('src:out_1', 'nowhere:in')])
        with pytest.raises(ValueError, match='shape'):
            src.write(0, np.zeros((2, P)))
        echoed.start()
        seen, sent = [], {}  # (cycle, block) read; cycle -> impulse position written
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end and (len(sent) < 6 or seen[-1][0] < max(sent) + 10):
            got = src.read(1.0)
            assert got is not None
            c, blk = got
            seen.append((c, blk[0]))
            out = np.zeros((1, P))
            if c % 40 == 10 and len(sent) < 6:  # an impulse every 40 cycles, at its own sample
                out[0, c % P] = 1.0
                if src.write(c + 1, out) == 0:
                    sent[c + 1] = c % P
            else:
                src.write(c + 1, out)
        assert src.write(seen[-1][0] - 3, np.zeros((1, P))) == 1  # it has run
        assert src.write(seen[-1][0] + 40, np.zeros((1, P))) == 2  # past the ring
        cycles = [c for c, _ in seen]
        assert cycles == list(range(cycles[0], cycles[0] + len(cycles)))
        y = np.concatenate([b for _, b in seen])
        lags = []
        for c, pos in sent.items():
            # the echo's answer may come late (silence), and a client that JACK (async
            # mode) did not wait for plays its last block again: the first one counts
            at = (c - cycles[0]) * P + pos
            lags += np.flatnonzero(np.abs(y[at:at + 8 * P]) > 0.5)[:1].tolist()
        assert len(lags) >= 4 and len(set(lags)) == 1 and lags[0] % P == 0, lags
        # a stalled reader: the ring keeps 16 blocks; those after are dropped and counted
        dropped = src.stats()['dropped']
        time.sleep(40 * P / src.samplerate)
        stop, n = threading.Event(), [0]

        def cycle(x):
            n[0] += 1
            if n[0] >= 60:
                stop.set()
            return np.zeros((1, P))
        counts = jackio.serve(src, cycle, stop)
        assert src.stats()['dropped'] > dropped
        # the gap is filled: every cycle from the stall on was answered, in order
        assert counts['dropped'] > 0 and counts['blocks'] == 60, counts
        done.set()
        echoed.join(5)
        st = echo.stats()
        # the C cycle itself: a small part of a period
        assert st['cycle_ns_sum'] / st['cycles'] < 0.25e9 * P / echo.samplerate, st
    finally:
        done.set()
        if echoed.is_alive():
            echoed.join(5)
        src.close()
        echo.close()


@pytest.mark.parametrize('server', [1024], indirect=True)
def test_a_managed_audio_node_is_silent_until_active_and_fades_out(server):
    """anc_audio with autostart false, on the JACK plant: unconfigured it publishes no
    frame and plays nothing; configured (inactive) its drives are exactly zero, the
    identification's noise included; active it plays (the aux noise, then control);
    deactivated its drives are zero again from fade_frames + 1 frames on; `shutdown`
    finalizes it."""
    import signal
    import threading
    import time

    import rclpy
    from sensor_msgs.msg import Image

    from anc_bringup import codec, lifecycle, qos

    env = {**os.environ, 'PYTHONUNBUFFERED': '1'}

    def start(exe, *args):
        return subprocess.Popen([str(BIN / exe), *map(str, args)], env=env, text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                stdin=subprocess.DEVNULL)

    cab = start('anc_jack_plant', '--server', server, '--paths', 'freefield', '--noise',
                'tonal', '--seconds', 0)
    assert 'anc_jack_plant_ready' in cab.stdout.readline()
    ports = json.dumps(['anc_jack_plant:ref_1', 'anc_jack_plant:mic_1', 'anc_jack_plant:mic_2'])
    node = start('anc_audio', '--ros-args', '-p', f'server:={server}', '-p', 'autostart:=false',
                 '-p', 'identify_seconds:=3.0', '-p', f'capture_from:={ports}',
                 '-p', 'playback_to:=["anc_jack_plant:spk_1", "anc_jack_plant:spk_2"]')
    err: list[str] = []
    threading.Thread(target=lambda: err.extend(iter(node.stderr.readline, '')),
                     daemon=True).start()
    drives: list[tuple[str, int, bool]] = []  # (state, frame, any non-zero)
    state = ['unconfigured']
    rclpy.init()
    watch = rclpy.create_node('audio_watch')

    def on_drive(msg):
        b, u = codec.decode_frame(msg, 2, 32, 2000, 'drive')
        drives.append((state[0], b, bool(np.any(u))))

    watch.create_subscription(Image, qos.DRIVE, on_drive, qos.FRAMES)
    cl = lifecycle.Client(watch, lambda t: rclpy.spin_once(watch, timeout_sec=t))

    def wait(seconds):
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            rclpy.spin_once(watch, timeout_sec=0.05)

    try:
        assert cl.get('anc_audio', 60.0) == 'unconfigured'
        wait(2.0)
        for label, goal, hold in (('configure', 'inactive', 2.0), ('activate', 'active', 4.0),
                                  ('deactivate', 'inactive', 2.0)):
            ok, why = cl.set('anc_audio', label)
            assert ok, (why, ''.join(err)[-2000:])
            state[0] = goal if label != 'activate' else 'active'
            if label == 'deactivate':
                state[0] = 'deactivated'
            wait(hold)
        assert node.poll() is None, ''.join(err)[-2000:]
        ok, why = cl.set('anc_audio', 'shutdown')  # muted at once; finalized
        assert ok and cl.get('anc_audio') == 'finalized', (why, ''.join(err)[-2000:])
    finally:
        watch.destroy_node()
        rclpy.try_shutdown()
        for p, sig in ((node, signal.SIGINT), (cab, signal.SIGTERM)):
            if p.poll() is None:
                p.send_signal(sig)
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    assert not [d for d in drives if d[0] == 'unconfigured']  # no frame before configure
    inactive = [d for d in drives if d[0] == 'inactive']
    active = [d for d in drives if d[0] == 'active']
    assert inactive and not any(nz for *_, nz in inactive)
    assert any(nz for *_, nz in active), active[-5:]
    off = [d for d in drives if d[0] == 'deactivated']
    first = off[0][1]
    assert off and not any(nz for _, b, nz in off if b > first + 8 + 1 + 2), off[:12]
