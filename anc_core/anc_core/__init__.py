"""anc_core: the DSP of the DecNet-LMS ANC reference implementation (no ROS imports).

What lives where:
  paths        path-set format (.npz), validation, the rooms' acoustics, diagnostics
  pathsets     the built-in sets (room, freefield, cabins) and names -> path sets
  noise        reference-noise generators (white, car, tonal, WAV)
  plant        streaming FIR plant with explicit state; session signals (x, d, eta)
  kernels      compiled (numba) streaming kernels shared by plant, controllers, engine
  controllers  the registry: off, dc_fxlms, c_fxlms, inverse_fxlms, decnet_lms, deep_manc,
               wiener (drive/adapt contract)
  decnet, deep_manc  the two networks: training, checkpoints, inference
  identify     the self-calibration's schedule: identify, track, detect, re-identify
  estimator    its joint least squares of S and P, solved off the frame path
  session      the session's configuration and events, as the graph carries them
  runtime      the controller's frame cycle: acceptance, swaps, fades, clip, guard
  host         around it: HostParams, the session's model, builds (the nodes' core)
  simruntime   the simulator's frame cycle: plant, drive gate, counts
  simloop      the simulator's lockstep and realtime sessions (the node's core)
  engine       offline closed-loop sessions, frame by frame (the same two runtimes)
  metrics      NR, EMSE learning curves, convergence time, reference correlations
  wiener       the optimal causal FIR controller of a plant (the bound)
  levels       the reference level and the drive the paths need; errors, fields: the
               shared error type and the configuration dataclasses' range checks
  theory       Eq. (10) prefiltering modeling error, theory and simulation
  experiments  reproductions of the paper's figures, and studies
  cli          the ``anc`` command line; argtypes its argument types
  bench        ``make bench``'s core part (``python -m anc_core.bench``)

Usage::

    from anc_core import engine, pathsets, plant
    ps = pathsets.builtin('room')
    sig = plant.make_signals(ps, 'white', n=20000, seed=0)
    res = engine.run(ps, 'c_fxlms', sig)
"""

__version__ = '0.1.0'
