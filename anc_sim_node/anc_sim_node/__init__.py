"""ROS 2 simulator node for the ANC graph (thin adapter over :mod:`anc_core`).

The node executable ``anc_sim`` arrives with the node-graph issue; the package
builds now so that the colcon workspace is complete.
"""
