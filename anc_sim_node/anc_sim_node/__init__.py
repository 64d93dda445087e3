"""ROS 2 simulator node for the ANC graph (thin adapter over :mod:`anc_core`).

Executable ``anc_sim`` (:mod:`.sim_node`): publishes reference, error and disturbance
frames from the acoustic paths, closing the loop with the controller's drives.
"""
