"""ROS 2 controller node for the ANC graph (thin adapter over :mod:`anc_core`).

Executable ``anc_controller`` (:mod:`.controller_node`): runs the selected controller on
the simulator's frames and publishes the speaker drives.
"""
