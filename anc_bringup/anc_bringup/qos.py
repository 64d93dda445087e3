"""Topic names and QoS of the ANC graph (DESIGN.md section 3)."""

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

REFERENCE = '/anc/reference'
ERROR = '/anc/error'
DRIVE = '/anc/drive'
DISTURBANCE = '/anc/disturbance'
CONFIG = '/anc/config'
METRICS = '/anc/metrics'
DIAGNOSTICS = '/diagnostics'
CLOCK = '/clock'
# The managed controller's transitions (lifecycle_msgs/TransitionEvent, rcl's own topic)
TRANSITIONS = '/anc_controller/transition_event'
# The simulator's monitor stream (blocks of e, d, u as played) for a live view
MONITOR_STREAM = '/anc/monitor'
# anc_view's derived values as ROS topics (its ``republish``: for a recorder's bag), all
# std_msgs/Float32MultiArray
VIEW_DERIVED = ('/anc/view/nr_1s', '/anc/view/nr_total', '/anc/view/emse',
                '/anc/view/drive_rms', '/anc/view/drive_peak', '/anc/view/spectrum')

# Frames: reliable, deep enough that a lockstep session loses nothing.
FRAMES = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                    depth=100, durability=DurabilityPolicy.VOLATILE)
# A monitor's frames (anc_view): best effort, so that the publishers keep no
# acknowledgement state for it and a monitor that falls behind loses frames, never the loop.
MONITOR = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT,
                     history=HistoryPolicy.KEEP_LAST, depth=100,
                     durability=DurabilityPolicy.VOLATILE)
# The view's derived values: latched with a history, so that a recorder matched a moment
# after they began (discovery is not instant on a loaded machine) still gets them all.
DERIVED = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                     history=HistoryPolicy.KEEP_LAST, depth=1000,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Config: latched for late joiners.
CONFIG_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                        history=HistoryPolicy.KEEP_LAST, depth=1,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
STATUS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                    depth=50, durability=DurabilityPolicy.VOLATILE)
