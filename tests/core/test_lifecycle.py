"""anc_core.lifecycle: the managed-node transitions and a manager's orders, without DDS."""

from __future__ import annotations

import pytest

from anc_core import lifecycle


class Fleet:
    """Nodes that obey (or refuse, where told) and log the calls they get."""

    def __init__(self, refuse=()):
        self.calls, self.refuse = [], set(refuse)

    def __call__(self, node, label):
        self.calls.append((node, label))
        if (node, label) in self.refuse:
            return False, f'{node} cannot {label}'
        return True, ''


def test_valid_transitions_follow_the_managed_node_design():
    assert lifecycle.goal('unconfigured', 'configure') == 'inactive'
    assert lifecycle.goal('inactive', 'activate') == 'active'
    assert lifecycle.goal('active', 'deactivate') == 'inactive'
    assert lifecycle.goal('inactive', 'cleanup') == 'unconfigured'
    for st in ('unconfigured', 'inactive', 'active'):
        assert lifecycle.goal(st, 'shutdown') == 'finalized'
    with pytest.raises(lifecycle.LifecycleError, match="'activate': not valid from "
                                                       "unconfigured; valid there: configure"):
        lifecycle.check('unconfigured', 'activate')
    with pytest.raises(lifecycle.LifecycleError, match='unknown transition'):
        lifecycle.check('active', 'explode')
    with pytest.raises(lifecycle.LifecycleError, match='none'):
        lifecycle.check('finalized', 'configure')


def test_bring_up_configures_every_node_before_activating_any_in_order():
    f, states = Fleet(), {}
    out = lifecycle.bring_up(['a', 'b', 'c'], f, states)
    assert out.ok and f.calls == [('a', 'configure'), ('b', 'configure'), ('c', 'configure'),
                                  ('a', 'activate'), ('b', 'activate'), ('c', 'activate')]
    assert states == {'a': 'active', 'b': 'active', 'c': 'active'}
    f.calls.clear()
    assert lifecycle.bring_up(['a', 'b', 'c'], f, states).ok and not f.calls  # already up


def test_a_failed_configure_stops_the_bring_up_and_takes_down_what_came_up():
    f, states = Fleet(refuse={('b', 'configure')}), {}
    out = lifecycle.bring_up(['a', 'b', 'c'], f, states)
    assert not out.ok and out.failed[:2] == ('b', 'configure')
    assert out.why() == 'b: configure failed: b cannot configure'
    assert ('c', 'configure') not in f.calls  # nothing after the failure
    assert f.calls[-1] == ('a', 'cleanup') and states['a'] == 'unconfigured'
    assert states.get('b', 'unconfigured') == 'unconfigured'


def test_a_failed_activate_mutes_the_active_ones_first_then_cleans_up_in_reverse():
    f, states = Fleet(refuse={('c', 'activate')}), {}
    out = lifecycle.bring_up(['a', 'b', 'c'], f, states)
    assert not out.ok and out.failed[:2] == ('c', 'activate')
    down = f.calls[f.calls.index(('c', 'activate')) + 1:]
    assert down == [('b', 'deactivate'), ('a', 'deactivate'),
                    ('c', 'cleanup'), ('b', 'cleanup'), ('a', 'cleanup')]
    assert set(states.values()) == {'unconfigured'}


def test_take_down_goes_in_reverse_and_goes_on_past_a_failure():
    f, states = Fleet(refuse={('b', 'deactivate')}), {'a': 'active', 'b': 'active',
                                                       'c': 'inactive'}
    out = lifecycle.take_down(['a', 'b', 'c'], f, states)
    assert out.failed[:2] == ('b', 'deactivate')
    assert f.calls == [('b', 'deactivate'), ('a', 'deactivate'), ('c', 'cleanup'),
                       ('a', 'cleanup')]
    assert states == {'a': 'unconfigured', 'b': 'active', 'c': 'unconfigured'}
