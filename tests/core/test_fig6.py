"""Fig. 6: the primary path change happens at the stated sample; the experiment's outputs."""

import csv
import json

import numpy as np

from anc_core import controllers, engine, metrics, pathsets
from anc_core.controllers import ControllerConfig
from anc_core.experiments import fig6
from anc_core.plant import StreamingFIR


def test_switch_happens_at_the_stated_sample_in_the_offline_engine(room):
    moved = pathsets.builtin('room-moved')
    ps, other, n0, sig = fig6.session(seconds=3.0, switch_s=1.25, seed=3)
    assert n0 == 2500 and ps.name == 'room' and other.name == 'room-moved'
    d_room = StreamingFIR(room.primary)(sig.x)
    d_moved = StreamingFIR(moved.primary)(sig.x)
    np.testing.assert_array_equal(sig.d[:, :n0], d_room[:, :n0])
    np.testing.assert_array_equal(sig.d[:, n0:], d_moved[:, n0:])
    assert np.all(sig.d[:, n0] != d_room[:, n0])  # the change is at n0, not later
    # Closed loop: up to n0 the session equals one with the room all along, from n0 on not.
    same = fig6.session(seconds=3.0, switch_s=3.0, seed=3)[3]
    np.testing.assert_array_equal(same.x, sig.x)
    a = engine.run(room, 'dc_fxlms', sig, ControllerConfig())
    b = engine.run(room, 'dc_fxlms', same, ControllerConfig())
    np.testing.assert_array_equal(a.e[:, :n0], b.e[:, :n0])
    assert np.all(a.e[:, n0] != b.e[:, n0])
    off = engine.run(room, 'off', sig)
    np.testing.assert_allclose(off.e - off.eta, sig.d, rtol=0, atol=1e-15)


def test_a_fixed_controller_cannot_follow_the_change_and_the_bound_is_recomputed(room):
    moved = pathsets.builtin('room-moved')
    ps, _, n0, sig = fig6.session(seconds=12.0, switch_s=6.0, seed=4)
    w_room = engine.run(room, 'wiener', sig, ControllerConfig())
    w_moved = engine.run(moved, 'wiener', sig, ControllerConfig())
    t, v_room = metrics.emse_linear(w_room.e, w_room.eta, ps.fs)
    _, v_moved = metrics.emse_linear(w_moved.e, w_moved.eta, ps.fs)
    before, after = (t > 3) & (t < 6), t > 9
    # room's optimum, kept fixed, loses more than 10 dB when the source moves ...
    rise = metrics.db(v_room[after].mean()) - metrics.db(v_room[before].mean())
    assert rise > 10, rise
    # ... while the optimum recomputed for the moved source stays within 6 dB of before
    assert metrics.db(v_moved[after].mean()) < metrics.db(v_room[before].mean()) + 6


def test_quick_experiment_writes_png_csv_and_summary(tmp_path):
    s = fig6.run(tmp_path, seconds=8.0, switch_s=4.0, methods=['dc_fxlms', 'c_fxlms'],
                 progress=False)
    assert s['switch_sample'] == 8000
    for f in ('fig6.png', 'fig6.csv', 'fig6_summary.json'):
        assert (tmp_path / f).stat().st_size > 0
    with open(tmp_path / 'fig6.csv') as f:
        rows = list(csv.reader(f))
    assert rows[0] == ['time_s', 'off', 'dc_fxlms', 'c_fxlms', 'wiener']
    assert len(rows) == 1 + 800  # 10-ms EMSE windows
    summ = json.loads((tmp_path / 'fig6_summary.json').read_text())
    m = summ['methods']
    dc_default = controllers.REGISTRY['dc_fxlms'].default_mu
    assert m['dc_fxlms']['mu'] == fig6.step_sizes()['dc_fxlms'] == dc_default
    assert m['off']['mu'] is None and summ['step'] == 'normalized'
    for alg in ('dc_fxlms', 'c_fxlms'):
        assert m[alg]['emse_before_db'] < m['off']['emse_before_db'] - 6  # it controls
        assert m[alg]['emse_before_db'] >= m['wiener']['emse_before_db'] - 1.0  # bound
        assert m[alg]['emse_first_second_after_db'] > m[alg]['emse_before_db']  # the jump
        assert {'emse_after_db', 'recovery_to_3db_s', 'above_wiener_after_db'} <= set(m[alg])


def test_step_sizes_from_a_fig5_summary(tmp_path):
    f = tmp_path / 'fig5_summary.json'
    f.write_text(json.dumps({'methods': {'c_fxlms': {'mu': 0.001}, 'wiener': {'mu': None}}}))
    mu = fig6.step_sizes(f)
    assert mu['c_fxlms'] == 0.001 and 'deep_manc' not in mu
    assert mu['dc_fxlms'] == controllers.REGISTRY['dc_fxlms'].default_mu
