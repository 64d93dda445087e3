"""ROS side shared by the ANC nodes: frame codec, QoS profiles, launcher, parameter tool.

  codec     sensor_msgs/Image (32FC1) frames <-> numpy, with validation
  qos       the graph's QoS profiles and topic names
  launcher  ``anc launch``: runs the graph as supervised processes
  paramtool ``anc param get/set``: the parameter services ``ros2 param`` uses
"""
