"""ROS 2 controller node for the ANC graph (thin adapter over :mod:`anc_core`).

The node executable ``anc_controller`` arrives with the node-graph issue; the
package builds now so that the colcon workspace is complete.
"""
