"""The experiments run on any path set: a file set for Figs. 4-6, the Fig. 5 tuning cached
per set and noise, and the built-in pairs of Fig. 6."""

import csv
import json

import numpy as np

from anc_core import cli, pathsets
from anc_core.experiments import fig5, fig6
from anc_core.paths import PathSet


def _file_set(tmp_path, name, base='room-far', gain=0.1):
    ps = pathsets.builtin(base)
    return str(PathSet(gain * ps.primary, gain * ps.secondary, ps.fs,
                       dict(ps.meta, name=name)).save(tmp_path / f'{name}.npz'))


def test_fig4_on_a_file_set_and_channel(tmp_path, capsys):
    f = _file_set(tmp_path, 'seatA')
    out = tmp_path / 'fig4'
    assert cli.main(['experiment', 'fig4', '--out', str(out), '--quick', '--paths', f,
                     '--channel', '2']) == 0
    s = json.loads((out / 'fig4_summary.json').read_text())
    assert s['channel'] == 2 and s['paths'] == f
    for r in s['rows']:
        # theory and simulation agree; the free field of the set has (almost) no error
        assert abs(r['theory_reverberant_db'] - r['sim_reverberant_db']) < 1
        if r['L'] >= 64:  # long enough to span the free field's 16-sample delay
            assert r['theory_freefield_db'] < r['theory_reverberant_db'] - 20
    # the modeling error is the set's own: a gain does not change it, the channel does
    same = fig4_rows(tmp_path / 'b', 'room-far', 2)
    assert np.allclose([r['theory_reverberant_db'] for r in s['rows']],
                       [r['theory_reverberant_db'] for r in same], atol=1e-6)
    other = fig4_rows(tmp_path / 'c', 'room-far', 1)
    assert not np.allclose([r['theory_reverberant_db'] for r in same],
                           [r['theory_reverberant_db'] for r in other], atol=0.1)
    assert cli.main(['experiment', 'fig4', '--out', str(out), '--quick', '--paths', f,
                     '--channel', '3']) == 2
    assert 'channel 3 out of range 1..2' in capsys.readouterr().err


def fig4_rows(out, name, channel):
    from anc_core.experiments import fig4
    return fig4.run(out, quick=True, paths_name=name, channel=channel - 1)['rows']


def test_fig6_on_a_file_set_needs_switch_to(tmp_path, capsys):
    f = _file_set(tmp_path, 'seatB')
    g = _file_set(tmp_path, 'seatB-moved', base='room-far-moved')
    assert cli.main(['experiment', 'fig6', '--out', str(tmp_path / 'x'), '--quick',
                     '--paths', f]) == 2
    assert '--switch-to' in capsys.readouterr().err
    s = fig6.run(tmp_path / 'f6', seconds=6.0, switch_s=3.0, methods=['dc_fxlms'],
                 progress=False, paths_name=f, switch_to=g)
    assert s['paths_before'] == 'seatB' and s['paths_after'] == 'seatB-moved'
    m = s['methods']
    assert m['dc_fxlms']['emse_before_db'] < m['off']['emse_before_db'] - 6
    with open(tmp_path / 'f6' / 'fig6.csv') as fh:
        assert next(csv.reader(fh)) == ['time_s', 'off', 'dc_fxlms', 'wiener']
    # a switch to a set with other secondary paths is refused
    h = _file_set(tmp_path, 'other', base='room', gain=0.2)
    assert cli.main(['experiment', 'fig6', '--out', str(tmp_path / 'y'), '--quick',
                     '--paths', f, '--switch-to', h]) == 2
    assert 'secondary paths differ' in capsys.readouterr().err


def test_fig6_builtin_pairs():
    assert fig6.switch_target('room') == 'room-moved'
    assert fig6.switch_target('room-far') == 'room-far-moved'
    assert fig6.switch_target('x.npz', 'y.npz') == 'y.npz'


def test_fig5_tuning_is_cached_per_set_and_noise(tmp_path, capsys):
    ps = pathsets.resolve(_file_set(tmp_path, 'seatC'))
    n = 8000
    first = fig5.tuned_steps(ps, ['dc_fxlms'], n, 'white', L=160)
    assert 'from the cache' not in capsys.readouterr().out
    again = fig5.tuned_steps(ps, ['dc_fxlms'], n, 'white', L=160)
    assert again == first
    out = capsys.readouterr().out
    assert 'from the cache' in out and 'dc_fxlms' in out
    grid = first['dc_fxlms']['grid']
    assert all(r['mu'] < 2 or not r['stable'] for r in grid)  # normalized steps only
    # another noise is another tuning
    fig5.tuned_steps(ps, ['dc_fxlms'], n, 'tonal', L=160)
    assert 'from the cache' not in capsys.readouterr().out
