import numpy as np
import pytest

from anc_core import pathsets, theory
from anc_core.metrics import db


@pytest.mark.parametrize('case', ['room', 'freefield'])
def test_eq10_theory_matches_simulation(case):
    ps = pathsets.builtin(case).channel(0)
    for L in (16, 64, 112, 160, 208, 256):
        eps, dpow = theory.eq10_modeling_error(ps.primary[0, 0], ps.secondary[0, 0], L)
        sim = theory.simulated_modeling_error(ps, L, n=20_000, seed=L)
        assert abs(float(db(eps / dpow)) - float(db(sim))) < 1.0, (case, L)


def test_special_case_unit_secondary_path_has_no_modeling_error():
    # s_kk = 1 and L = Lp: R_P = R_Pk = R_kk and eps = 0 (Sec. II-B).
    rng = np.random.default_rng(0)
    p = rng.standard_normal(32)
    eps, dpow = theory.eq10_modeling_error(p, np.array([1.0]), 32)
    assert eps / dpow < 1e-12


def test_reverberant_floor_stays_high_free_field_vanishes():
    room = pathsets.builtin('room').channel(0)
    ff = pathsets.builtin('freefield').channel(0)
    eps_room = [theory.eq10_modeling_error(room.primary[0, 0], room.secondary[0, 0], L)
                for L in (128, 256)]
    eps_ff, dff = theory.eq10_modeling_error(ff.primary[0, 0], ff.secondary[0, 0], 128)
    norm = [e / d for e, d in eps_room]
    assert norm[1] > 1e-4  # longer controllers do not remove the prefiltering error
    assert norm[1] > 0.5 * norm[0] * 0.1
    assert eps_ff / dff < 1e-10


def test_short_controller_cannot_reach_delayed_primary():
    # L shorter than the primary delay difference: nothing can be cancelled.
    ff = pathsets.builtin('freefield').channel(0)
    eps, dpow = theory.eq10_modeling_error(ff.primary[0, 0], ff.secondary[0, 0], 4)
    assert eps / dpow > 0.99


def test_bad_length():
    with pytest.raises(ValueError, match='L must be positive'):
        theory.eq10_modeling_error(np.ones(4), np.ones(2), 0)
