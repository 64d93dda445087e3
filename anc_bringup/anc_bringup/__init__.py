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
  bagcli    the ``anc bag/replay/rerun/analyze`` commands
"""
