"""A newcomer's path: the ``anc`` subcommands the README shows, run as the venv's console
script (``.venv/bin/anc``, ``.venv/bin/anc_sim`` ...) in a clean environment: no
AMENT_PREFIX_PATH, no PYTHONPATH, so that nothing ``make`` or the test session sets up can
hide a missing set-up. Small arguments (sessions of a few seconds, one-cell sweeps); the
commands that train or run experiments for minutes are run with a bad input only (refused,
with the input named, nothing left at --out): their full runs are in tests/core. Every step
asserts behaviour: exit codes, files produced and readable, messages naming the bad input,
no --out after a refused command.
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import pathlib
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

BIN = pathlib.Path(sys.executable).parent  # the venv's bin/: its console scripts
NODE_ARGS = ['--ros-args']


def clean_env() -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ('AMENT_PREFIX_PATH', 'PYTHONPATH')}
    env['PYTHONUNBUFFERED'] = '1'
    return env


def run(exe: str, *args, cwd, timeout: float = 180, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / exe), *map(str, args)], cwd=cwd, env=clean_env(),
                          capture_output=True, text=True, timeout=timeout, **kw)


def anc(*args, cwd, **kw) -> subprocess.CompletedProcess:
    return run('anc', *args, cwd=cwd, **kw)


def anc_many(argvs, cwd) -> list[subprocess.CompletedProcess]:
    """Independent ``anc`` commands side by side (each is mostly its start-up)."""
    with concurrent.futures.ThreadPoolExecutor(3) as ex:
        return list(ex.map(lambda argv: anc(*argv, cwd=cwd), argvs))


def ok(p: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert p.returncode == 0, (p.args, p.returncode, p.stderr[-3000:])
    assert 'Traceback' not in p.stderr, p.stderr[-3000:]
    return p


def refused(p: subprocess.CompletedProcess, *names: str, out=None) -> str:
    """Exit 2 with one clear line (no traceback) naming each of ``names``; nothing at
    ``out``."""
    text = p.stdout + p.stderr
    assert p.returncode == 2, (p.args, p.returncode, text[-3000:])
    assert 'Traceback' not in text, text[-3000:]
    for n in names:
        assert n in text, (n, text[-3000:])
    if out is not None:
        assert not os.path.lexists(out), f'{out} left after the refused {p.args[1:3]}'
    return text


@pytest.fixture(scope='module')
def work(tmp_path_factory):
    return tmp_path_factory.mktemp('newcomer')


@pytest.fixture(scope='module')
def recorded(work):
    """`anc launch --record` of a short lockstep session, as the README's first step."""
    b = work / 'run1'
    ok(anc('launch', '--algorithm', 'c_fxlms', '--seconds', 4, '--mode', 'lockstep',
           '--record', b, cwd=work, timeout=240))
    return b


def _chunks_reported(text: str) -> int:
    return int(re.search(r'Chunks:\s+(\d+)', text).group(1))


def test_the_offline_commands_run_from_a_clean_environment(work):
    from anc_core import paths

    ok(anc('paths', 'build', 'freefield', '--out', 'ff.npz', cwd=work))
    assert paths.load(work / 'ff.npz').name == 'freefield'
    show = ok(anc('paths', 'show', 'ff.npz', '--png', 'ff.png', cwd=work))
    assert 'stability margin' in show.stdout and (work / 'ff.png').stat().st_size > 1000
    ps = paths.load(work / 'ff.npz')
    np.save(work / 'p.npy', ps.primary[:, 0, :])  # (mics, taps) per source
    for m in range(ps.K):
        np.save(work / f's{m}.npy', ps.secondary[:, m, :])
    ok(anc('paths', 'import', '--out', 'imp.npz', '--fs', ps.fs, '--source-fs', ps.fs,
           '--Lp', ps.primary.shape[-1], '--Ls', ps.secondary.shape[-1],
           '--primary', 'p.npy', '--secondary', *[f's{m}.npy' for m in range(ps.K)],
           cwd=work))
    assert np.allclose(paths.load(work / 'imp.npz').secondary, ps.secondary, atol=1e-6)

    ok(anc('run', '--algorithm', 'c_fxlms', '--paths', 'ff.npz', '--seconds', 1, '--L', 32,
           '--out', 'run', cwd=work))
    s = json.loads((work / 'run' / 'summary.json').read_text())
    with np.load(work / 'run' / 'signals.npz') as z:
        assert z['e'].shape == (ps.K, ps.fs) and s['algorithm'] == 'c_fxlms'
    # refused: the bad name in the message, and no --out made
    refused(anc('run', '--algorithm', 'c_fxlsm', '--seconds', 1, '--out', 'run2', cwd=work),
            "'c_fxlsm'", 'c_fxlms', out=work / 'run2')
    refused(anc('run', '--algorithm', 'off', '--paths', 'nope.npz', '--seconds', 1,
                '--out', 'run3', cwd=work), 'nope.npz', out=work / 'run3')

    ok(anc('identify', '--paths', 'freefield', '--seconds', 0.5, '--out', 'id.npz', cwd=work))
    assert paths.load(work / 'id.npz').secondary.shape[:2] == (ps.K, ps.K)
    cmp = ok(anc('compare', '--paths', 'freefield', '--seconds', 1, '--L', 32,
                 '--algorithms', 'off,c_fxlms', '--out', 'cmp', cwd=work))
    assert 'c_fxlms' in cmp.stdout
    assert len(json.loads((work / 'cmp' / 'compare.json').read_text())) == 2
    (work / 'spec.yaml').write_text('axes:\n  algorithm: [c_fxlms]\nfixed:\n  paths: '
                                    'freefield\n  seconds: 1\n  L: 32\n')
    ok(anc('sweep', 'spec.yaml', '--out', 'sw', '--workers', 1, cwd=work))
    ok(anc('sweep', 'report', 'sw', cwd=work))
    assert (work / 'sw' / 'results.parquet').is_file() and (work / 'sw' / 'report.txt').is_file()

    # the long ones: refused at once, naming the bad input, nothing left at --out
    long = ((['train', 'decnet', '--paths', 'nope'], "'nope'"),
            (['train', 'deep_manc', '--paths', 'freefield', '--noise', 'nois'], 'nois'),
            (['experiment', 'fig4', '--quick', '--paths', 'nope'], "'nope'"),
            (['experiment', 'fig5', '--quick', '--paths', 'nope'], "'nope'"),
            (['experiment', 'fig6', '--quick', '--paths', 'nope'], 'nope'),
            (['experiment', 'robust', '--quick', '--paths', 'nope'], "'nope'"),
            (['experiment', 'selfcal', '--quick', '--algorithms', 'c_fxlm'], "'c_fxlm'"))
    outs = [work / f'refused-{argv[1]}' for argv, _ in long]
    for p, (_, name), out in zip(anc_many([[*argv, '--out', out] for (argv, _), out in
                                           zip(long, outs, strict=True)], work),
                                 long, outs, strict=True):
        refused(p, name, out=out)


def test_the_graph_and_bag_commands_run_from_a_clean_environment(work, recorded):
    from anc_bringup import bag

    info = ok(anc('bag', 'info', recorded, cwd=work)).stdout
    assert 'Integrity:         ok' in info
    # the session's own (simulated) time beside the recording's wall-clock duration
    m = re.search(r'Session time:\s+([\d.]+) s', info)
    assert m and abs(float(m.group(1)) - 4.0) < 1e-6, info
    an = ok(anc('analyze', recorded, '--out', 'an', cwd=work))
    summ = json.loads((work / 'an' / 'summary.json').read_text())
    assert len(summ['nr_db_overall']) == 2 and (work / 'an' / 'psd.png').is_file()
    assert 'reading run1' in an.stderr  # progress (stderr)
    # the message lookups of rerun need the ROS shares: found without AMENT_PREFIX_PATH
    rr = ok(anc('rerun', recorded, '--algorithm', 'off', '--out', 'run1-off', cwd=work))
    assert 'rerun off' in rr.stderr and 'writing' in rr.stderr  # progress
    assert json.loads(rr.stdout.splitlines()[-1])['frames'] == 4 * 2000 // 32
    with bag.BagReader(work / 'run1-off', verify='deep') as r:
        assert r.topics['/anc/error'].count == 4 * 2000 // 32
    refused(anc('rerun', recorded, '--algorithm', 'off', '--out', 'run1-off', cwd=work),
            'run1-off')  # exists: refused before any work
    refused(anc('rerun', recorded, '--algorithm', 'offf', '--out', 'run1-x', cwd=work),
            "'offf'", out=work / 'run1-x')
    # replay paces by session time: the 4-s session takes about 4 s at rate 1, whatever the
    # (faster) lockstep recording took, and says so
    rp = ok(anc('replay', recorded, '--rate', 1, '--topics', '/anc/reference', cwd=work,
                timeout=120))
    rep = [json.loads(x)['anc_replay'] for x in rp.stdout.splitlines()
           if x.startswith('{"anc_replay"')][-1]
    assert rep['paced_by'].startswith('session time') and 'session time' in rp.stderr
    assert rep['published']['/anc/reference'] == 4 * 2000 // 32
    assert rep['play_s'] > 0.9 * (4.0 - 32 / 2000), rep
    fast = ok(anc('replay', recorded, '--rate', 0, cwd=work, timeout=120)).stdout
    assert '"paced_by": "unpaced"' in fast

    # repair of an interrupted recording, then info: the same chunks counted by both
    cut = work / 'cut'
    shutil.copytree(recorded, cut)
    f = cut / 'run1_0.mcap'
    f.write_bytes(f.read_bytes()[:-200])  # the summary and footer lost, as on SIGKILL
    refused(anc('bag', 'info', cut, cwd=work), 'anc bag repair')
    rp = ok(anc('bag', 'repair', cut, cwd=work))
    n = json.loads(rp.stdout)['recovered_chunks']
    assert f'in {n} chunks recovered' in rp.stderr
    with bag.BagReader(recorded) as r:
        whole = len(r.chunk_indexes)
    assert n == whole  # every chunk of the recording is intact
    assert _chunks_reported(ok(anc('bag', 'info', cut, cwd=work)).stdout) == n

    # a reader that goes away (`anc bag info BAG | head`) ends the command quietly
    r_fd, w_fd = os.pipe()
    os.close(r_fd)
    p = subprocess.run([str(BIN / 'anc'), 'bag', 'info', str(recorded)], stdout=w_fd,
                       stderr=subprocess.PIPE, text=True, env=clean_env(), timeout=60)
    os.close(w_fd)
    assert p.returncode == 141 and p.stderr == '', (p.returncode, p.stderr)


def test_launch_refuses_bad_parameters_before_anything_starts(work):
    """Misspelled names (params file, -p), an algorithm the graph does not run: exit 2 with
    the nearest valid name, and no bag directory made; a value the simulator refuses once
    started leaves no bag either."""
    b = work / 'never'
    (work / 'typo.yaml').write_text('anc_controller:\n  ros__parameters:\n    algoritm: off\n')
    from anc_bringup import graphparams
    b2 = work / 'never2'
    typo, dash_p, alg, oracle, late = anc_many(
        [['launch', '--params-file', 'typo.yaml', '--record', b],
         ['launch', '--seconds', 1, '--record', b, '--ros-args', '-p', 'frame_sise:=16'],
         ['launch', '--algorithm', 'c_fxlsm', '--record', b],
         ['launch', '--algorithm', 'wiener'],
         # found bad by the simulator itself, after the recorder made its bag: removed
         ['launch', '--paths', 'nope.npz', '--record', b2]], work)
    refused(late, 'nope.npz', 'no frame was recorded', out=b2)
    refused(typo, "'algoritm'", "did you mean 'algorithm'", out=b)
    refused(dash_p, "'frame_sise'", "did you mean 'frame_size'", out=b)
    text = refused(alg, "'c_fxlsm'", out=b)
    listed = text.split('valid ones are ')[1].split()[:len(graphparams.graph_algorithms())]
    assert [a.strip(',') for a in listed] == graphparams.graph_algorithms()
    assert 'wiener' not in text  # the graph refuses it: it is not offered
    refused(oracle, 'offline oracle', 'anc run')


@pytest.mark.parametrize('exe, args, bad, near', [
    ('anc_sim', ['-p', 'frame_sise:=16'], 'frame_sise', 'frame_size'),
    ('anc_controller', ['--params-file', 'ctrl.yaml'], 'algoritm', 'algorithm'),
    ('anc_record', ['-p', 'output:=rec', '-p', 'chunk_kb:=64'], 'chunk_kb', 'chunk_kib'),
    ('anc_replay', ['-p', 'bag:=run1', '-p', 'rat:=2.0'], 'rat', 'rate'),
])
def test_every_node_refuses_a_parameter_it_does_not_have(work, recorded, exe, args, bad,
                                                        near):
    (work / 'ctrl.yaml').write_text('anc_controller:\n  ros__parameters:\n    algoritm: '
                                    'off\n')
    p = run(exe, '--ros-args', *args, cwd=work, timeout=60)
    text = p.stderr  # every node's main: the error on stderr, named by the node, exit 2
    assert p.returncode == 2, (p.stdout + text)[-2000:]
    assert f"'{bad}' (did you mean '{near}'?)" in text and 'its parameters are' in text
    assert text.startswith(f'{exe}: error: ') and 'Traceback' not in text, text[-2000:]
    assert not (work / 'rec').exists()  # the recorder made no bag


def test_an_open_ended_session_runs_until_stopped(work):
    """`anc launch --seconds 0` runs until Ctrl-C: meanwhile `anc param` gets and sets (and
    refuses an unknown name, or an algorithm the graph does not run, listing what it
    accepts); SIGINT ends it with exit 0, the simulator's report and a finalized bag."""
    from anc_bringup import bag, graphparams

    b = work / 'open'
    p = subprocess.Popen([str(BIN / 'anc'), 'launch', '--seconds', '0', '--algorithm', 'c_fxlms',
                          '--record', str(b)], cwd=work, env=clean_env(),
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        t_end = time.monotonic() + 120
        while time.monotonic() < t_end and p.poll() is None and \
                sum(f.stat().st_size for f in b.glob('*.mcap')) < 20_000:
            time.sleep(0.2)  # until frames reach the bag: the controller serves then
        got = anc('param', 'get', 'anc_controller', 'algorithm', cwd=work, timeout=60)
        assert got is not None and got.returncode == 0 and got.stdout.strip() == 'c_fxlms'
        text = refused(anc('param', 'set', 'anc_controller', 'algoritm', 'off', cwd=work),
                       "'algoritm' (did you mean 'algorithm'?)")
        assert 'its parameters are' in text
        text = refused(anc('param', 'set', 'anc_controller', 'algorithm', 'c_fxlsm',
                           cwd=work), "'c_fxlsm'")
        assert text.rstrip().endswith(', '.join(graphparams.graph_algorithms()))
        ok(anc('param', 'set', 'anc_controller', 'algorithm', 'dc_fxlms', cwd=work))
        time.sleep(2.0)
        assert p.poll() is None  # still running: 0 is "until stopped"
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, out[-3000:]
    assert 'Traceback' not in out
    report = [json.loads(x) for x in out.splitlines() if x.startswith('{"nr_db"')]
    assert report and report[-1]['frames'] > 0
    with bag.BagReader(b, verify='deep') as r:
        assert r.topics['/anc/reference'].count >= report[-1]['frames'] - 1


def test_launch_routes_each_forwarded_parameter_to_the_node_that_has_it():
    from anc_bringup import launcher
    from anc_bringup.params import ParameterNameError

    nodes = (launcher.SIM, launcher.CTRL)
    doc = launcher.build_params(None, {'seconds': 2.0}, {})
    rest = launcher.route_ros_args(
        doc, ['-p', 'frame_size:=16', '-p', 'anc_controller:L:=32', '-p', 'use_sim_time:=true',
              '-r', '__ns:=/x'], nodes)
    assert rest == ['-r', '__ns:=/x']
    sim, ctrl = (doc[n]['ros__parameters'] for n in nodes)
    assert sim == {'seconds': 2.0, 'frame_size': 16, 'use_sim_time': True}
    assert ctrl == {'L': 32, 'use_sim_time': True}
    launcher.check(doc, nodes)
    with pytest.raises(ParameterNameError, match="did you mean 'frame_size'"):
        launcher.route_ros_args({}, ['-p', 'frame_sise:=16'], nodes)
    with pytest.raises(ValueError, match="no node 'anc_simm'"):
        launcher.route_ros_args({}, ['-p', 'anc_simm:seconds:=1'], nodes)
    # a wildcard section reaches every node: only names that every node has
    with pytest.raises(ParameterNameError, match="'seconds'"):
        launcher.check({'/**': {'ros__parameters': {'seconds': 1.0}}}, nodes)
    launcher.check({'/**': {'ros__parameters': {'use_sim_time': True}}}, nodes)
    # types and ranges of the tables, and the controller's read-only session_* names
    with pytest.raises(ValueError, match='anc_sim seconds must be a number in 0 .. 1e'):
        launcher.check({'anc_sim': {'ros__parameters': {'seconds': -1.0}}}, nodes)
    with pytest.raises(ValueError, match='session_fs.*read-only'):
        launcher.check({'anc_controller': {'ros__parameters': {'session_fs': 8000}}}, nodes)


def test_a_launcher_killed_while_its_nodes_start_takes_them_with_it(work):
    """SIGKILL of `anc launch` as soon as it has started its nodes (they are still importing,
    before their tie to it): every node, the recorder included, ends within 15 s."""
    # TMPDIR: the params file a killed launcher cannot remove stays in the test's folder
    p = subprocess.Popen([str(BIN / 'anc'), 'launch', '--seconds', '3000', '--record',
                          str(work / 'killed')], cwd=work,
                         env={**clean_env(), 'TMPDIR': str(work)},
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True)
    kids: list[str] = []
    try:
        t_end = time.monotonic() + 60
        while len(kids) < 3 and time.monotonic() < t_end and p.poll() is None:
            kids = subprocess.run(['pgrep', '-P', str(p.pid)], capture_output=True,
                                  text=True).stdout.split()
            time.sleep(0.02)
        assert len(kids) == 3, kids
    finally:
        p.kill()
        p.wait()
    alive, t_end = kids, time.monotonic() + 15
    while alive and time.monotonic() < t_end:
        time.sleep(0.2)
        alive = [k for k in alive if os.path.exists(f'/proc/{k}') and
                 'Z' not in open(f'/proc/{k}/stat').read().split()[2]]
    for k in alive:  # not ours to leave behind
        os.kill(int(k), signal.SIGKILL)
    assert not alive, f'nodes still running after the launcher died: {alive}'
