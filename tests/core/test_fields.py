"""The configuration dataclasses' range checks: each helper refuses what is outside its
range (bools, NaN and infinities included where it says so) with its one message, and
lets the edges through."""

import dataclasses
import math

import pytest

from anc_core import fields


@dataclasses.dataclass
class C:
    n: object = 1
    x: object = 1.0


@pytest.mark.parametrize('check, good, bad, message', [
    (lambda o: fields.positive_ints(o, ('n',), 'Net '), [1, 7], [0, -1, True, 1.0],
     'Net n must be a positive integer'),
    (lambda o: fields.int_at_least(o, 'n', 0), [0, 3], [-1, False, 2.0],
     'n must be an integer >= 0'),
    (lambda o: fields.int_at_least(o, 'n', 0, integral=True), [0, 2.0], [-1, 2.5, math.nan],
     'n must be an integer >= 0'),
    (lambda o: fields.int_within(o, 'n', 0, 8, ' (0 = auto)'), [0, 8, 4.0], [9, -1, 1.5, True],
     r'n must be an integer in 0 \.\. 8 \(0 = auto\)'),
    (lambda o: fields.above(o, ('n',), finite=True), [1e-9, 5], [0, -1, math.nan, math.inf],
     'n must be > 0'),
    (lambda o: fields.above(o, ('n',), say='positive'), [1, math.inf], [0, math.nan],
     'n must be positive'),
    (lambda o: fields.at_least(o, ('n',), 0, finite=True), [0, 2.5], [-0.1, math.inf],
     'n must be >= 0'),
    (lambda o: fields.within(o, 'n', 0, 200, ' dB'), [0, 200, 3.5], [201, -1, math.nan, True,
                                                                    'x'],
     r'n must be in 0 \.\. 200 dB'),
    (lambda o: fields.one_of(o, 'n', ('a', 'b'), 'Net '), ['a', 'b'], ['c', None],
     'Net n must be one of a, b'),
])
def test_each_range_check_passes_its_edges_and_refuses_the_rest_by_name(check, good, bad,
                                                                         message):
    for v in good:
        check(C(n=v))
    for v in bad:
        with pytest.raises(ValueError, match=message):
            check(C(n=v))


def test_the_error_class_is_the_callers():
    class MyError(ValueError):
        pass

    with pytest.raises(MyError, match='x must be a number in'):
        fields.within(C(x=-1.0), 'x', 0, 1, say='a number in', error=MyError)
