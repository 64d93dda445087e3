"""The nodes' common main: a signal during start-up is an interrupt, not a traceback."""

import rclpy

from anc_bringup import nodemain


def test_a_context_shut_down_while_the_node_is_built_ends_as_an_interrupt(capsys):
    """A launcher's SIGINT can shut rclpy's context down while a node is still being
    created: rcl then refuses the node's publishers (RCLError, context invalid). That is
    the stop it was asked for: exit 0, no traceback, no report of a node never made."""

    from std_msgs.msg import String

    def make():
        node = rclpy.create_node('anc_started_too_late')
        rclpy.shutdown()  # what rclpy's signal handler does on SIGINT
        node.create_publisher(String, 'anc_test', 1)  # the rest of the node's set-up
        return node

    code = nodemain.run('anc_test', make, lambda node: 0, report=lambda node: {},
                        close=lambda node: None)
    assert code == 0
    out = capsys.readouterr()
    assert 'anc_test' not in out.out and 'error' not in out.err
    assert not rclpy.ok()


def test_an_rcl_error_of_a_live_context_is_not_hidden():
    import pytest
    from rclpy._rclpy_pybind11 import RCLError

    def make():
        raise RCLError('a real failure')

    with pytest.raises(RCLError):
        nodemain.run('anc_test', make, lambda node: 0, report=None, close=lambda node: None)
