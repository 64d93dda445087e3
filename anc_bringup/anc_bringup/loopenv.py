"""The process settings of the nodes that carry the control loop (simulator, controller),
applied on import, before numpy loads BLAS and before rmw reads its settings at init (a
value the environment already sets is kept):

- one BLAS thread: the per-frame matrix products are small, and idle OpenBLAS threads spin
  and steal the cores the other node needs (measured: decnet_lms at 1.1x instead of 5x
  real time in lockstep);
- synchronous publication in rmw_fastrtps: lockstep is a chain of small messages, and a
  synchronous publish cuts the latency of each hop (measured, c_fxlms: 7.3x against 4.9x
  real time).
"""

import os

for _name, _value in (('OPENBLAS_NUM_THREADS', '1'), ('OMP_NUM_THREADS', '1'),
                      ('RMW_FASTRTPS_PUBLICATION_MODE', 'SYNCHRONOUS')):
    os.environ.setdefault(_name, _value)
