"""The manual's parameter tables are the nodes' declared tables: every parameter a node
declares is documented with its default, and nothing documented is missing from it."""

from __future__ import annotations

import pathlib
import re

import pytest

from anc_bringup import graphparams

ROOT = pathlib.Path(__file__).resolve().parents[2]
ROW = re.compile(r'^\| `([A-Za-z_]+)`(?:, `([A-Za-z_, `]+))? \| ([^|]*) \|')


def _rows(doc: str, heading: str) -> dict[str, str]:
    """name -> the default column of the first table after ``heading`` in ``doc``."""
    text = (ROOT / doc).read_text()
    i = text.index(heading)
    rows, started = {}, False
    for line in text[i:].splitlines()[1:]:
        m = ROW.match(line)
        if m:
            started = True
            names = [m.group(1)] + re.findall(r'[A-Za-z_]+', m.group(2) or '')
            for n in names:
                rows[n] = m.group(3).strip()
        elif started and not line.startswith('|'):
            break
    return rows


def _shown(v) -> str:
    """A declared default as the tables print it."""
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, str):
        return f'`{v}`' if v else "`''`"
    return str(v)


@pytest.mark.parametrize('doc, heading, table', [
    ('docs/graph.md', '### anc_sim', 'SIM'),
    ('docs/graph.md', '### anc_controller', 'CONTROLLER'),
    ('docs/recording.md', '**anc_record**', 'RECORDER'),
])
def test_a_manual_table_lists_every_declared_parameter_with_its_default(doc, heading, table):
    declared = dict(getattr(graphparams, table))
    if table == 'CONTROLLER':  # the managed node's own, beside the host's
        declared.update(graphparams.MANAGED)
    read_only = set(graphparams.CONTROLLER_SESSION) if table == 'CONTROLLER' else set()
    declared.update({n: (None,) for n in read_only})  # declared once /anc/config is in
    rows = _rows(doc, heading)
    assert set(rows) == set(declared), (sorted(set(declared) - set(rows)),
                                        sorted(set(rows) - set(declared)))
    for name, (default, *_rest) in declared.items():
        if name in read_only or isinstance(default, list):
            continue  # 'from /anc/config'; lists are described in words
        if rows[name] == '(required)':  # a value the node cannot start without
            assert default == '', (name, default)
            continue
        assert rows[name] == _shown(default), (name, rows[name], default)


def test_the_audio_nodes_own_parameters_are_in_its_manual_with_their_defaults():
    """docs/audio.md lists the audio node's parameters beyond the controller's table (which
    the README lists), each with its declared default."""
    own = {n: v for n, v in graphparams.AUDIO.items() if n not in graphparams.CONTROLLER}
    own.update(graphparams.MANAGED)  # a managed node's own
    rows = _rows('docs/audio.md', '**Parameters:**')
    assert set(rows) == set(own), (sorted(set(own) - set(rows)), sorted(set(rows) - set(own)))
    for name, (default, *_rest) in own.items():
        if not isinstance(default, list):
            assert rows[name] == _shown(default), (name, rows[name], default)


def test_the_views_parameters_are_in_its_manual_with_their_defaults():
    rows = _rows('docs/view.md', '**Parameters**')
    assert set(rows) == set(graphparams.VIEW)
    for name, (default, *_rest) in graphparams.VIEW.items():
        assert rows[name] == _shown(default), (name, rows[name], default)


def test_the_replay_parameters_the_manual_names_are_the_declared_ones():
    text = (ROOT / 'docs/recording.md').read_text()
    para = text[text.index('**anc_replay**'):text.index('Replaying a bag into')]
    named = set(re.findall(r'`([a-z_]+)` \(|Parameters: `([a-z_]+)`|, `([a-z_]+)`', para))
    named = {n for group in named for n in group if n}
    assert set(graphparams.REPLAY) <= named | {'bag'}, set(graphparams.REPLAY) - named


@pytest.fixture
def rcl():
    import rclpy

    rclpy.init()
    yield rclpy
    rclpy.try_shutdown()


def test_ros_sees_each_declared_range_and_enforces_it_on_a_set(rcl):
    """`ros2 param describe` shows every table range as the integer or floating-point range
    of its parameter, and a set out of range is refused naming the parameter."""
    from rclpy.parameter import Parameter

    from anc_bringup.params import declare

    node = rcl.create_node('anc_param_ranges')
    try:
        declare(node, graphparams.CONTROLLER)
        for name, (_, _, _, rng) in graphparams.CONTROLLER.items():
            d = node.describe_parameter(name)
            got = d.integer_range or d.floating_point_range
            if rng is None:
                assert not got, name
                continue
            assert (got[0].from_value, got[0].to_value) == rng, name
        res = node.set_parameters([Parameter('mu', value=500.0)])[0]
        assert not res.successful and 'mu' in res.reason
        assert node.get_parameter('mu').value == graphparams.CONTROLLER['mu'][0]
        assert node.set_parameters([Parameter('mu', value=0.5)])[0].successful
    finally:
        node.destroy_node()


def test_an_out_of_range_start_up_value_is_refused_with_the_tables_message(rcl):
    from rclpy.parameter import Parameter

    from anc_bringup.params import declare

    node = rcl.create_node('anc_param_ranges2', parameter_overrides=[
        Parameter('frame_size', value=5000)])
    try:
        with pytest.raises(ValueError, match=r'frame_size must be an integer in 0 \.\. 4096'):
            declare(node, graphparams.SIM, read_only=True)
    finally:
        node.destroy_node()


def test_a_string_parameter_with_choices_refuses_any_other_value_by_name():
    """The tables carry the choices of a string parameter: declare and the launcher's
    check refuse another value naming the choices (and the nearest one), every default is
    one of them, and a valid value passes as it is."""
    from anc_bringup.params import coerce

    tables = {'SIM': graphparams.SIM, 'RECORDER': graphparams.RECORDER,
              'REPLAY': graphparams.REPLAY, 'AUDIO': graphparams.AUDIO}
    seen = 0
    for tname, table in tables.items():
        for name, (default, _ptype, _text, rng) in table.items():
            if not (rng and all(isinstance(c, str) for c in rng)):
                continue
            seen += 1
            assert default in rng, (tname, name, default, rng)
            assert coerce(name, rng[-1], table[name]) == rng[-1]
            with pytest.raises(ValueError, match=f'{name} must be one of '
                                                 f'{re.escape(", ".join(rng))}'):
                coerce(name, rng[0] + 'x', table[name])
    assert seen >= 5  # mode (sim, audio), pace, compression, resampler
    with pytest.raises(ValueError, match="did you mean 'log'"):
        coerce('pace', 'logg', graphparams.REPLAY['pace'])


def test_the_hosts_typed_parameters_are_the_controller_table_with_its_defaults():
    """anc_core.host.HostParams (what the nodes hand the host) has exactly the controller
    table's parameters, with the table's defaults; a name it does not have is refused."""
    import dataclasses

    from anc_core.controllers import ControllerError
    from anc_core.host import HostParams

    fields = {f.name: f.default for f in dataclasses.fields(HostParams)}
    table = {n: v[0] for n, v in graphparams.CONTROLLER.items()}
    assert fields == table
    with pytest.raises(ControllerError, match="not a controller parameter: frame_sise"):
        HostParams.of({'frame_sise': 6})
