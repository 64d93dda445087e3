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

# Frames: reliable, deep enough that a lockstep session loses nothing.
FRAMES = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                    depth=100, durability=DurabilityPolicy.VOLATILE)
# Config: latched for late joiners.
CONFIG_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                        history=HistoryPolicy.KEEP_LAST, depth=1,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
STATUS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                    depth=50, durability=DurabilityPolicy.VOLATILE)
