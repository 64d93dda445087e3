"""A DecNet checkpoint's config is checked field by field, at its documented bounds: the
bound itself is accepted, one step beyond is refused with a message naming the field."""

import pytest

from anc_core.decnet import checkpoint
from anc_core.decnet.checkpoint import CheckpointError

GOOD = {'K': 2, 'D': 64, 'H': 32, 'tau': 5, 'fs': 2000, 'scale': 1.0}
BOUNDS = {'K': (1, 64), 'D': (1, 4096), 'H': (1, 65536), 'tau': (0, 4096),
          'fs': (1, 384000)}


@pytest.mark.parametrize('field', list(BOUNDS))
def test_each_integer_field_at_and_past_its_bounds(field):
    lo, hi = BOUNDS[field]
    for ok in (lo, hi):
        checkpoint.check_config({**GOOD, field: ok}, None, 'm')
    for bad in (lo - 1, hi + 1, float(lo), True, None, str(lo)):
        with pytest.raises(CheckpointError, match=f'^m: config {field} must be an integer '
                                                  f'in {lo}..{hi}'):
            checkpoint.check_config({**GOOD, field: bad}, None, 'm')


def test_the_output_scale_is_a_finite_positive_number():
    for ok in (1e-12, 1, 3.5):
        checkpoint.check_config({**GOOD, 'scale': ok}, None, 'm')
    for bad in (0, -1.0, float('inf'), float('nan'), True, '1', None):
        with pytest.raises(CheckpointError, match='^m: config scale must be'):
            checkpoint.check_config({**GOOD, 'scale': bad}, None, 'm')
    with pytest.raises(CheckpointError, match='must be a JSON object'):
        checkpoint.check_config([GOOD], None, 'm')


def test_the_config_must_fit_the_path_set(room):
    pd = int(room.direct_delays()['primary'].min())
    checkpoint.check_config({**GOOD, 'tau': pd - 1}, room, 'm')
    for bad, words in (({'tau': pd}, 'must be below the primary'),
                       ({'K': 3}, 'has K = 3'), ({'fs': 4000}, 'trained at fs 4000')):
        with pytest.raises(CheckpointError, match=words):
            checkpoint.check_config({**GOOD, **bad}, room, 'm')
