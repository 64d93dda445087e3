"""anc sweep: spec validation, a real Dask scheduler with two workers, and resume after a
kill with every row present exactly once."""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from anc_core import cli, engine, metrics, pathsets, plant, sweep
from anc_core.controllers import ControllerConfig

SPEC = """
axes:
  algorithm: [dc_fxlms, c_fxlms]
  seed: [0, 1, 2]
fixed:
  paths: freefield
  noise: white
  seconds: 1.5
  L: 32
"""


def write(tmp_path, text=SPEC):
    f = tmp_path / 'spec.yaml'
    f.write_text(text)
    return f


@pytest.mark.parametrize('text, message', [
    ('axes: {colour: [red]}', "unknown axis 'colour'"),
    ('axes: {algorithm: [nope]}', "unknown algorithm 'nope'"),
    ('axes: {seed: []}', 'empty'),
    ('axes: {L: [0]}', 'out of range'),
    ('axes: {mu: [fast]}', 'is not a float'),
    ('axes: [1, 2]', 'must be mappings'),
    ('axes: {seed: [1]}\nfixed: {seed: 2}', 'both an axis and fixed'),
    (': : :', 'not valid YAML'),
])
def test_bad_specs_are_refused_before_any_work(tmp_path, capsys, text, message):
    rc = cli.main(['sweep', str(write(tmp_path, text)), '--out', str(tmp_path / 'o')])
    assert rc == 2 and message in capsys.readouterr().err
    assert not (tmp_path / 'o').exists()


def test_a_cell_is_the_same_run_as_anc_run():
    cell = next(sweep.Spec.from_dict({'axes': {'seed': [4]}, 'fixed': {
        'paths': 'freefield', 'algorithm': 'c_fxlms', 'seconds': 1.0, 'L': 32}}).cells())
    row = sweep.run_cell(cell)
    ps = pathsets.builtin('freefield')
    sig = plant.make_signals(ps, 'white', ps.fs, 4, -40.0)
    res = engine.run(ps, 'c_fxlms', sig, ControllerConfig(L=32))
    assert row['nr_db'] == [float(v) for v in metrics.nr_db(res.d, res.e)]
    assert row['error'] is None and row['diverged'] is False


def _free_port():
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def _stop(procs):
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def test_sweep_on_a_real_scheduler_with_two_workers(tmp_path):
    port = _free_port()
    dask = os.path.join(os.path.dirname(sys.executable), 'dask')
    env = dict(os.environ, OPENBLAS_NUM_THREADS='1')
    procs = [subprocess.Popen([dask, 'scheduler', '--host', '127.0.0.1', '--port', str(port),
                               '--no-dashboard'], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)]
    try:
        for _ in range(2):
            procs.append(subprocess.Popen(
                [dask, 'worker', f'tcp://127.0.0.1:{port}', '--nthreads', '1',
                 '--no-dashboard'], env=env, stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL))
        from dask.distributed import Client
        with Client(f'tcp://127.0.0.1:{port}', timeout='30s') as c:
            c.wait_for_workers(2, timeout=60)
        out = tmp_path / 'cluster'
        assert cli.main(['sweep', str(write(tmp_path)), '--out', str(out),
                         '--scheduler', f'tcp://127.0.0.1:{port}']) == 0
        rows = sweep.read_parquet(out)
        assert len(rows) == 6 and all(r['error'] is None for r in rows)
        assert all(min(r['nr_db']) > 10 for r in rows)
        meta = json.loads((out / 'sweep.json').read_text())
        assert meta['versions']['distributed'] and meta['cells'] == 6
    finally:
        _stop(procs)


def test_a_killed_sweep_resumes_with_every_row_once(tmp_path):
    spec = write(tmp_path, SPEC.replace('seed: [0, 1, 2]', 'seed: [0, 1, 2, 3, 4, 5]')
                 .replace('paths: freefield', 'paths: room').replace('seconds: 1.5',
                                                                      'seconds: 20'))
    out = tmp_path / 'resume'
    env = dict(os.environ, OPENBLAS_NUM_THREADS='1')
    p = subprocess.Popen([sys.executable, '-m', 'anc_core.cli', 'sweep', str(spec), '--out',
                          str(out), '--workers', '1'], env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        t_end = time.monotonic() + 240
        while time.monotonic() < t_end and len(list((out / 'cells').glob('*.json'))) < 2:
            time.sleep(0.05)
        assert p.poll() is None, 'the sweep ended before it could be killed'
        os.killpg(p.pid, signal.SIGKILL)  # the sweep and its worker processes
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.wait(10)
    done_before = len(list((out / 'cells').glob('*.json')))
    assert 2 <= done_before < 12
    assert cli.main(['sweep', str(spec), '--out', str(out), '--workers', '1',
                     '--resume']) == 0
    rows = sweep.read_parquet(out)
    ids = [r['cell_id'] for r in rows]
    assert len(ids) == 12 and len(set(ids)) == 12
    assert sorted((r['algorithm'], r['seed']) for r in rows) == sorted(
        (a, s) for a in ('dc_fxlms', 'c_fxlms') for s in range(6))


def test_a_bad_value_anywhere_on_an_axis_is_refused(tmp_path, capsys):
    rc = cli.main(['sweep', str(write(tmp_path, 'axes: {noise: [white, pink]}')), '--out',
                   str(tmp_path / 'o')])
    assert rc == 2 and "unknown noise 'pink'" in capsys.readouterr().err
