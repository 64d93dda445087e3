"""ROS side shared by the ANC nodes: frame codec, QoS profiles, launcher, parameter tool,
recorder, replay and bags.

  codec     sensor_msgs/Image (32FC1) frames <-> numpy, with validation
  qos       the graph's QoS profiles and topic names
  launcher  ``anc launch``: runs the graph as supervised processes
  paramtool ``anc param get/set``: the parameter services ``ros2 param`` uses
  bag       rosbag2 bags (MCAP): writer, reader, info, repair
  recorder  node ``anc_record``: records sessions to bags
  replay    node ``anc_replay``: republishes a bag with its /clock
  session   a recorded session as arrays; rerun: the session with another controller
  graphparams  the parameter tables of the nodes (declared by them, checked by launch)
  params    declaring a table, refusing unknown names, coercing values
  bagcli    the ``anc bag/replay/rerun/analyze`` commands
"""

import os as _os
import sys as _sys


def _default_ament_prefix():
    """The ros-jazzy wheels and the bag writer look message packages up under
    AMENT_PREFIX_PATH (``PREFIX/share/PKG``); installed in a venv, the shares are under the
    interpreter's own prefix. Every ROS-side entry point imports this package first (the
    ``anc`` command registers its ROS subcommands from here; the nodes import its codec
    and parameters), so here, once, before any node, message lookup or child process: unset
    (or naming no prefix that holds the messages), AMENT_PREFIX_PATH gets ``sys.prefix``
    when the shares are there. A set-up that provides them (a sourced Jazzy) is kept."""
    def has_msgs(prefix: str) -> bool:
        return _os.path.isdir(_os.path.join(prefix, 'share', 'std_msgs'))

    have = [p for p in _os.environ.get('AMENT_PREFIX_PATH', '').split(_os.pathsep) if p]
    if has_msgs(_sys.prefix) and not any(has_msgs(p) for p in have):
        _os.environ['AMENT_PREFIX_PATH'] = _os.pathsep.join([*have, _sys.prefix])


_default_ament_prefix()
