"""anc_core: the DSP of the DecNet-LMS ANC reference implementation (no ROS imports).

What lives where:
  paths        path-set format (.npz), validation, built-in sets (room, freefield, room-moved)
  noise        reference-noise generators (white, car, tonal, WAV)
  plant        streaming FIR plant with explicit state; session signals (x, d, eta)
  kernels      compiled (numba) streaming kernels shared by plant, controllers, engine
  controllers  the registry: off, dc_fxlms, c_fxlms, wiener (drive/adapt contract)
  engine       offline closed-loop sessions, frame by frame
  metrics      NR, EMSE learning curves, convergence time
  theory       Eq. (10) prefiltering modeling error, theory and simulation
  experiments  reproductions of the paper's figures
  cli          the ``anc`` command line

Usage::

    from anc_core import engine, paths, plant
    ps = paths.builtin('room')
    sig = plant.make_signals(ps, 'white', n=20000, seed=0)
    res = engine.run(ps, 'c_fxlms', sig)
"""

__version__ = '0.1.0'
