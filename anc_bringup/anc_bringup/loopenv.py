"""The process settings of the nodes that carry the control loop (simulator, controller),
applied on import, before numpy loads BLAS and before rmw reads its settings at init (a
value the environment already sets is kept):

- one BLAS thread: the per-frame matrix products are small, and idle OpenBLAS threads spin
  and steal the cores the other node needs (measured: decnet_lms at 1.1x instead of 5x
  real time in lockstep);
- synchronous publication in rmw_fastrtps: lockstep is a chain of small messages, and a
  synchronous publish cuts the latency of each hop (measured, c_fxlms: 7.3x against 4.9x
  real time);
- Fast DDS's discovery profile ``fastdds.xml`` (:func:`discovery`), where no profile file
  is set: with the default announcements a node that starts beside others found them
  after 1.2-1.4 s or after 3.6 s, about half the time each.
"""

import os

for _name, _value in (('OPENBLAS_NUM_THREADS', '1'), ('OMP_NUM_THREADS', '1'),
                      ('RMW_FASTRTPS_PUBLICATION_MODE', 'SYNCHRONOUS')):
    os.environ.setdefault(_name, _value)


def discovery():
    """Fast DDS's discovery profile of the graph (``fastdds.xml``: a participant finds the
    others within a second of their start) where none is set."""
    if not {'FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE'} & set(os.environ) \
            and os.environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp') == 'rmw_fastrtps_cpp':
        os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = os.path.join(
            os.path.dirname(os.path.abspath(__file__)), 'fastdds.xml')


discovery()
