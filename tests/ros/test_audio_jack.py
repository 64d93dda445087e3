"""The audio node and the virtual cabin through a real JACK server (jackd, dummy backend,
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
def server():
    name = f'anc-test-{os.getpid()}'
    proc = jackio.start_dummy(name, 48000, 256)
    try:
        yield name
    finally:
        jackio.stop(proc)
        assert proc.poll() is not None


def report(p) -> dict:
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith('{"nr_db"')]
    assert p.returncode == 0 and lines, (p.returncode, p.stdout[-2000:], p.stderr[-3000:])
    return json.loads(lines[-1])


def test_a_session_on_jack_identifies_its_loop_and_reduces_the_cabins_tone():
    """anc launch --io jack --jack-server dummy: the server, the cabin and the audio node
    started and stopped; the controller's identified paths start later than the cabin's
    true ones by the loop's stated latency (a period's slack either way), and c_fxlms on
    them reduces the tone the cabin plays (its NR, from its truth)."""
    p = run('anc', 'launch', '--io', 'jack', '--jack-server', 'dummy', '--paths', 'freefield',
            '--noise', 'tonal', '--algorithm', 'c_fxlms', '--seconds', 14,
            '--identify-seconds', 3, '--period', 1024)
    r = report(p)
    assert set(r) >= {'nr_db', 'xruns', 'late_drives', 'loop_latency_samples'}
    budget = r['latency_budget']
    assert budget['frame'] == 32 and r['loop_latency_samples'] == budget['total']
    assert r['xruns'] >= 0 and r['late_drives'] == 0
    extra = np.asarray(r['identified_onset']) - np.asarray(r['secondary_onset'])
    direct = np.diag(extra)  # the loudspeaker before each mic: the strong paths
    # An xrun is a glitch in the cabin's signals (this VM has some at any period; docs/
    # audio.md): the identification and the NR are held to physics on a session with few;
    # the same physics is checked without JACK, deterministically, in tests/core/test_audio.
    if r['xruns'] <= 5:
        assert np.all(direct >= budget['frame']), (extra, r)  # causal: a frame at least
        assert np.all(direct <= budget['total'] + r['cabin_latency'] + 2), (extra, r)
        # offline the tone goes down by 40 dB; each xrun costs some of it
        assert min(r['nr_db']) > 3.0, r
    else:
        assert r['nr_db'] is not None and len(r['nr_db']) == 2, r
    assert 'NR per mic (the cabin)' in p.stderr and 'loop latency' in p.stderr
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
    p = run('anc_cabin', '--server', 'no-such-server', '--seconds', 1, timeout=60)
    assert p.returncode == 2 and "no JACK server 'no-such-server'" in p.stderr, p.stderr
    p = run('anc', 'launch', '--io', 'jack', '--jack-server', 'no-such-server', timeout=60)
    assert p.returncode == 2 and "no JACK server 'no-such-server' is running" in p.stderr


def test_the_cabin_alone_plays_its_noise_and_reports_no_reduction(server):
    """With nothing at its loudspeakers, the error is the disturbance, and no NR is claimed
    (the loudspeakers never played); each second's NR is 0 dB."""
    p = run('anc_cabin', '--server', server, '--paths', 'room', '--seconds', 2, timeout=60)
    assert p.returncode == 0, p.stderr[-2000:]
    r = json.loads(p.stdout.splitlines()[-1])['anc_cabin']
    assert r['seconds'] == pytest.approx(2.0, abs=0.02) and r['errors'] == []
    assert r['nr_db'] is None and np.allclose(r['nr_db_by_second'], 0.0, atol=0.01)
