"""``make bench``, nonlinear part: what a saturating loudspeaker costs the plant, and the
nonlinear baselines against their plain numpy per-sample loops, measured side by side.

- The plant: a c_fxlms session at K = 2, frame 1 (the room, white noise) with the linear
  loudspeakers and with ``sef:5``, alternated, median wall of each. Target: the curve adds
  at most 10 %.
- Each baseline (thf_fxlms, flann_fxlms, vfxlms, at their defaults but without whitening,
  frame 1, the room, ``sef:2``) against its numpy loop of :mod:`anc_core.reference` on the
  same first seconds, the two outputs compared (relative difference below 1e-9), the
  compiled one timed over a longer signal. Target: >= 20x the numpy loop.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from .. import engine, pathsets, plant, reference
from ..controllers import ControllerConfig

TARGET_PLANT_OVERHEAD = 1.10  # the nonlinear plant's session time over the linear one's
TARGET_BASELINE_VS_NUMPY = 20.0
BASELINES = ('thf_fxlms', 'flann_fxlms', 'vfxlms')


def _wall(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def bench_plant(ps, seconds: float, repeats: int, report) -> bool:
    sig = plant.make_signals(ps, 'white', int(seconds * ps.fs), seed=0)
    curve = engine.resolve_loudspeaker('sef:5', ps, sig.x)
    runs = {'linear': lambda: engine.run(ps, 'c_fxlms', sig, frame_size=1),
            'sef:5': lambda: engine.run(ps, 'c_fxlms', sig, frame_size=1, loudspeaker=curve)}
    for fn in runs.values():  # compile outside the timings
        fn()
    walls = {k: [] for k in runs}
    for _ in range(repeats):
        for k, fn in runs.items():
            walls[k].append(_wall(fn))
    med = {k: statistics.median(v) for k, v in walls.items()}
    ratio = med['sef:5'] / med['linear']
    ok = ratio <= TARGET_PLANT_OVERHEAD
    print(f'nonlinear plant: c_fxlms K={ps.K} frame 1, {seconds:g} s: linear '
          f'{seconds / med["linear"]:.0f}x, sef:5 {seconds / med["sef:5"]:.0f}x real time, '
          f'time ratio {ratio:.3f} (target <= {TARGET_PLANT_OVERHEAD:g}: '
          f'{"met" if ok else "NOT met"})')
    report['nonlinear_plant'] = {'seconds': seconds, 'repeats': repeats, 'walls_s': walls,
                                 'time_ratio': ratio}
    return ok


def _numpy(alg, ctrl, ps, sig, curve):
    args = (ps.primary, ps.secondary, ps.secondary, sig.x, sig.eta, ctrl.cfg.L, ctrl.mu)
    kw = dict(loudspeaker=curve, frame=1, normalized=True, eps=ctrl.cfg.eps)
    if alg == 'thf_fxlms':
        return reference.thf_fxlms_numpy(*args, beta=ctrl.beta, **kw)
    if alg == 'flann_fxlms':
        return reference.flann_fxlms_numpy(*args, order=ctrl.P, s=ctrl.s, **kw)
    return reference.vfxlms_numpy(*args, M=ctrl.M, s=1.0 / ctrl.inv_s, **kw)


def bench_baselines(ps, numpy_seconds: float, seconds: float, repeats: int, report) -> bool:
    cfg = ControllerConfig(whiten=0)
    long = plant.make_signals(ps, 'white', int(seconds * ps.fs), seed=1)
    n = int(numpy_seconds * ps.fs)
    short = plant.Signals(long.x[:, :n], long.d[:, :n], long.eta[:, :n])
    curve = engine.resolve_loudspeaker('sef:2', ps, long.x)
    ok = True
    rows = {}
    print(f'nonlinear baselines, frame 1, sef:2, L {cfg.L}: compiled over {seconds:g} s, '
          f'numpy loop over {numpy_seconds:g} s')
    print(f'  {"controller":<12} {"MACs/sample":>11} {"compiled":>10} {"numpy":>8} '
          f'{"ratio":>7} {"max rel diff":>12}')
    for alg in BASELINES:
        ctrl = engine.make_controller(alg, ps, cfg, short.x, loudspeaker=curve)
        res = engine.run(ps, alg, short, cfg, frame_size=1, loudspeaker=curve)
        t0 = time.perf_counter()
        e_np = _numpy(alg, ctrl, ps, short, curve)[0]
        np_wall = time.perf_counter() - t0
        diff = float(np.max(np.abs(res.e - e_np)) / np.max(np.abs(e_np)))
        walls = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            engine.run(ps, alg, long, cfg, frame_size=1, loudspeaker=curve)
            walls.append(time.perf_counter() - t0)
        rtf = seconds / statistics.median(walls)
        rtf_np = numpy_seconds / np_wall
        ratio = rtf / rtf_np
        good = ratio >= TARGET_BASELINE_VS_NUMPY and diff < 1e-9
        ok &= good
        macs = ctrl.macs_per_sample()
        print(f'  {alg:<12} {macs:>11} {rtf:>9.0f}x {rtf_np:>7.1f}x {ratio:>6.0f}x '
              f'{diff:>12.1e}{"" if good else "  NOT met"}')
        rows[alg] = {'macs_per_sample': macs, 'rtf': rtf, 'numpy_rtf': rtf_np, 'ratio': ratio,
                     'max_rel_diff': diff}
    print(f'  target: >= {TARGET_BASELINE_VS_NUMPY:g}x the numpy loop, equal to 1e-9: '
          f'{"met" if ok else "NOT met"}')
    report['nonlinear_baselines'] = rows
    return ok


def run(report, plant_seconds: float = 30.0, numpy_seconds: float = 2.0,
        seconds: float = 20.0, repeats: int = 5) -> bool:
    ps = pathsets.builtin('room')
    ok = bench_plant(ps, plant_seconds, repeats, report)
    ok &= bench_baselines(ps, numpy_seconds, seconds, 3, report)
    return ok


if __name__ == '__main__':
    import sys
    sys.exit(0 if run({}) else 1)
