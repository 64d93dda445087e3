import csv
import json

import numpy as np

from anc_core import cli


def test_run_writes_signals_and_summary(tmp_path, capsys):
    out = tmp_path / 'run'
    rc = cli.main(['run', '--algorithm', 'c_fxlms', '--paths', 'freefield', '--noise',
                   'white', '--seconds', '3', '--seed', '1', '--mu', '0.01', '--L', '32',
                   '--out', str(out)])
    assert rc == 0
    with np.load(out / 'signals.npz') as z:
        for k in ('x', 'd', 'e', 'u', 'eta'):
            assert z[k].dtype == np.float32
        assert z['e'].shape == (2, 6000)
    s = json.loads((out / 'summary.json').read_text())
    assert s['algorithm'] == 'c_fxlms' and s['mu'] == 0.01
    assert len(s['nr_db']) == 2 and min(s['nr_db']) > 10
    assert len(s['emse_db']['values']) == 300  # 3 s in 10 ms steps
    assert s['realtime_factor'] > 0
    assert 'NR per mic' in capsys.readouterr().out


def test_run_rejects_bad_input(tmp_path, capsys):
    rc = cli.main(['run', '--algorithm', 'nope', '--paths', 'room', '--seconds', '1',
                   '--out', str(tmp_path / 'new')])
    assert rc == 2
    assert "'nope'" in (err := capsys.readouterr().err) and 'valid ones are' in err
    assert not (tmp_path / 'new').exists()  # refused: no --out made
    rc = cli.main(['run', '--algorithm', 'off', '--paths', str(tmp_path / 'x.npz'),
                   '--seconds', '1', '--out', str(tmp_path)])
    assert rc == 2
    assert 'not found' in capsys.readouterr().err


def test_paths_build_and_show(tmp_path, capsys):
    f = tmp_path / 'ff.npz'
    assert cli.main(['paths', 'build', 'freefield', '--out', str(f)]) == 0
    assert cli.main(['paths', 'show', str(f), '--png', str(tmp_path / 'ff.png')]) == 0
    text = capsys.readouterr().out
    assert 'stability margin' in text
    assert (tmp_path / 'ff.png').stat().st_size > 10_000


def test_fig4_quick(tmp_path):
    assert cli.main(['experiment', 'fig4', '--out', str(tmp_path), '--quick']) == 0
    rows = list(csv.DictReader(open(tmp_path / 'fig4.csv')))
    assert list(rows[0]) == ['L', 'theory_reverberant_db', 'sim_reverberant_db',
                             'theory_freefield_db', 'sim_freefield_db']
    assert (tmp_path / 'fig4.png').exists()
    for r in rows:
        assert abs(float(r['theory_reverberant_db']) - float(r['sim_reverberant_db'])) < 1


def test_compare_prints_table(capsys):
    assert cli.main(['compare', '--paths', 'freefield', '--seconds', '2', '--L', '32',
                     '--algorithms', 'off,c_fxlms']) == 0
    out = capsys.readouterr().out
    assert 'c_fxlms' in out and 'NR mic1' in out


def test_train_decnet_and_run_with_it(tmp_path, capsys):
    out = tmp_path / 'dn'
    assert cli.main(['train', 'decnet', '--paths', 'freefield', '--out', str(out),
                     '--epochs', '1', '--H', '16', '--D', '16']) == 0
    meta = json.loads((out / 'decnet.json').read_text())
    assert meta['config']['H'] == 16 and meta['paths_name'] == 'freefield'
    assert len(meta['decoupling_db']['direct_residual_db']) == 2
    assert (out / 'decnet.safetensors').stat().st_size > 0
    assert 'crosstalk' in capsys.readouterr().out
    run = tmp_path / 'run'
    assert cli.main(['run', '--algorithm', 'decnet_lms', '--paths', 'freefield',
                     '--seconds', '2', '--L', '32', '--mu', '0.002', '--model-dir', str(out),
                     '--out', str(run)]) == 0
    s = json.loads((run / 'summary.json').read_text())
    assert s['macs_per_sample'] == 2 * 2 * 32 + 4 * (16 * 16 + 2 * 16)
    # a model of another path set is refused with a reason
    assert cli.main(['run', '--algorithm', 'decnet_lms', '--paths', 'room', '--seconds',
                     '1', '--model-dir', str(out), '--out', str(run)]) == 2
    assert 'trained for path set' in capsys.readouterr().err


def test_fig5_quick(tmp_path):
    assert cli.main(['experiment', 'fig5', '--out', str(tmp_path), '--quick', '--runs', '1',
                     '--seconds', '2']) == 0
    rows = list(csv.DictReader(open(tmp_path / 'fig5.csv')))
    assert set(rows[0]) >= {'time_s', 'dc_fxlms', 'c_fxlms', 'inverse_fxlms', 'decnet_lms',
                            'wiener'}
    s = json.loads((tmp_path / 'fig5_summary.json').read_text())
    for alg in ('dc_fxlms', 'c_fxlms', 'inverse_fxlms', 'decnet_lms'):
        m = s['methods'][alg]
        assert m['mu'] > 0 and m['steady_state_emse_db'] < s['off_emse_db']
        # nothing beats the bound by more than the estimation noise of a short run
        assert m['above_wiener_db'] > -1.0
    assert 'decnet_lms' in s['decoupling_db']
    assert (tmp_path / 'fig5.png').exists()


def test_a_diverged_run_says_so_and_writes_no_nan(tmp_path, capsys):
    """A step far too large: exit 3, diverged with the reason, and no NaN/Inf in any file
    (signals.npz is not written); a step that ends louder than no control is diverged too."""
    out = tmp_path / 'big'
    rc = cli.main(['run', '--algorithm', 'c_fxlms', '--paths', 'freefield', '--seconds', '2',
                   '--mu', '1e9', '--L', '32', '--out', str(out)])
    assert rc == 3 and 'diverged' in capsys.readouterr().err
    s = json.loads((out / 'summary.json').read_text())
    assert s['diverged'] and 'non-finite' in s['diverged_why']
    assert not (out / 'signals.npz').exists()
    out2 = tmp_path / 'louder'
    rc = cli.main(['run', '--algorithm', 'c_fxlms', '--paths', 'room', '--seconds', '2',
                   '--mu', '0.05', '--L', '32', '--out', str(out2)])
    s = json.loads((out2 / 'summary.json').read_text())
    assert s['diverged'] == (min(s['nr_db']) < 0 or not np.all(np.isfinite(s['nr_db'])))
    assert rc == (3 if s['diverged'] else 0)
    if (out2 / 'signals.npz').exists():
        with np.load(out2 / 'signals.npz') as z:
            assert all(np.all(np.isfinite(z[k])) for k in ('x', 'd', 'e', 'u', 'eta'))


def test_a_framed_run_is_guarded_as_the_graph(tmp_path, capsys):
    """--frame-size > 1 runs the graph's runtimes: a diverging step trips the guard, which
    backs off and holds; the run ends no louder than no control and writes finite signals."""
    out = tmp_path / 'g'
    rc = cli.main(['run', '--algorithm', 'c_fxlms', '--paths', 'room', '--seconds', '4',
                   '--frame-size', '32', '--mu', '50', '--out', str(out)])
    assert rc == 0 and 'the guard tripped' in capsys.readouterr().err
    s = json.loads((out / 'summary.json').read_text())
    assert s['guard']['guard_trips'] > 0 and s['guard']['back_offs'] > 0
    assert min(s['nr_db']) > -0.1 and not s['diverged']
    with np.load(out / 'signals.npz') as z:
        assert all(np.all(np.isfinite(z[k])) for k in ('e', 'u'))


def test_bad_arguments_name_their_range_and_bad_files_their_problem(tmp_path, capsys):
    from anc_core import pathsets
    for argv, message in ((['run', '--L', '100000000', '--out', str(tmp_path / 'a')],
                           'out of range 1..4096'),
                          (['train', 'decnet', '--D', '100000000', '--out', str(tmp_path)],
                           'out of range 1..4096'),
                          (['run', '--seconds', '0', '--out', str(tmp_path / 'b')],
                           'out of range')):
        try:
            rc = cli.main(argv)
        except SystemExit as exc:
            rc = exc.code
        assert rc == 2 and message in capsys.readouterr().err
    assert cli.main(['run', '--algorithm', 'off', '--seconds', '1', '--out',
                     '/proc/no/such']) == 2
    assert '--out /proc/no/such: cannot create it' in capsys.readouterr().err
    f = tmp_path / 'ps.npz'
    pathsets.builtin('freefield').save(f)
    z = dict(np.load(f))
    z['secondary'] = z['secondary'] * (1 + 1j)
    np.savez(tmp_path / 'complex.npz', **z)
    assert cli.main(['paths', 'show', str(tmp_path / 'complex.npz')]) == 2
    assert 'complex values' in capsys.readouterr().err


def test_a_command_that_fails_leaves_no_out(tmp_path, capsys):
    """A failure after the command made its --out (fig6 makes it at its start) removes what
    it wrote; an --out that was there before is left alone; a diverged run (exit 3) keeps
    its summary."""
    out = tmp_path / 'f6'
    assert cli.main(['experiment', 'fig6', '--quick', '--paths', 'freefield',
                     '--out', str(out)]) == 2
    assert 'switch-to' in capsys.readouterr().err and not out.exists()
    before = tmp_path / 'there'
    before.mkdir()
    (before / 'keep.txt').write_text('mine')
    assert cli.main(['experiment', 'fig6', '--quick', '--paths', 'freefield',
                     '--out', str(before)]) == 2
    assert (before / 'keep.txt').read_text() == 'mine'
    assert cli.main(['run', '--algorithm', 'c_fxlms', '--paths', 'freefield', '--seconds', '1',
                     '--mu', '1e9', '--L', '32', '--out', str(tmp_path / 'big')]) == 3
    assert (tmp_path / 'big' / 'summary.json').is_file()
