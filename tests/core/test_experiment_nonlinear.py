"""``anc experiment nonlinear`` end to end on a small grid: its files, its physics (the
saturation costs c_fxlms, the oracle inverse recovers it where the drive sits on the knee,
the claim computed from the same rows), the single-channel part, bad arguments."""

import json

import pytest

from anc_core import cli


def test_small_grid_end_to_end(tmp_path, capsys):
    out = tmp_path / 'nl'
    rc = cli.main(['experiment', 'nonlinear', '--out', str(out), '--sets', 'room',
                   '--noises', 'white', '--eta2', 'inf,5', '--levels', '', '--seconds', '8',
                   '--methods', 'off,c_fxlms,thf_fxlms,oracle_inverse,decnet_lms',
                   '--workers', '1', '--part', 'sets'])
    assert rc == 0
    for f in ('nonlinear_summary.json', 'nonlinear_table.md', 'nonlinear_eta2.png',
              'nonlinear_emse.png'):
        assert (out / f).stat().st_size > 0, f
    s = json.loads((out / 'nonlinear_summary.json').read_text())
    assert not s['errors']
    case = s['cases']['room/white']
    lin, sat = case['eta2']['inf'], case['eta2']['5']
    assert sat['c_fxlms']['nr_db'] < lin['c_fxlms']['nr_db'] - 2.0  # the curve costs
    assert sat['oracle_inverse']['nr_db'] > sat['c_fxlms']['nr_db'] + 1.0
    assert lin['c_fxlms']['nr_db'] > lin['off']['nr_db'] + 10
    assert 0.2 < sat['c_fxlms']['rms_over_knee'] < 2  # the drive sits on the knee
    claim = case['claim']['5']
    gap = sat['oracle_inverse']['nr_db'] - sat['c_fxlms']['nr_db']
    assert claim['gap_db'] == pytest.approx(gap, abs=0.01)
    assert claim['decnet_decoupling_db']['joint_residual_db']
    assert 'Claim holds' in (out / 'nonlinear_table.md').read_text()


def test_literature_part(tmp_path):
    from anc_core.experiments import nonlinear as nl

    s = nl.literature(tmp_path, seconds=6.0, noises=('white',), levels=(0.1, 1.0),
                      progress=False)
    by = {t['level']: t for t in s['trend']}
    # far above the knee nothing recovers; an inverse recovers at 0.1 u_ref
    assert by[1.0]['c_fxlms_loss_db'] > by[0.1]['c_fxlms_loss_db'] > 0.5
    assert by[0.1]['oracle_inverse_loss_db'] < 0.5 * by[0.1]['c_fxlms_loss_db']
    assert (tmp_path / 'literature_table.md').read_text().count('| white |') == 2


@pytest.mark.parametrize('args, message', [
    (['--methods', 'c_fxlms:through'], 'unknown'),
    (['--methods', 'nope'], 'unknown'),
    (['--eta2', '0'], 'eta2'),
    (['--eta2', 'x'], 'not a number'),
    (['--levels', '-1'], 'levels'),
    (['--sets', 'nowhere'], 'nowhere'),
])
def test_bad_arguments_refused(tmp_path, capsys, args, message):
    rc = cli.main(['experiment', 'nonlinear', '--out', str(tmp_path / 'x'), *args])
    assert rc != 0
    assert message in capsys.readouterr().err
    assert not (tmp_path / 'x' / 'nonlinear_summary.json').exists()
