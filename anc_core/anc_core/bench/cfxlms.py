"""Where the FxLMS controllers' time goes at K = 8 (frame 1), the measurements behind
docs/cabin.md's c_fxlms paragraph. Run with ``python -m anc_core.bench.cfxlms``; one
thread, white noise, each part side by side in one process.

  k8     dc_fxlms, c_fxlms, inverse_fxlms and wiener on cabin8 at frame 1
         (``bench_scale.measure``, the figure of issue #22's target)
  room   the same controllers on ``room`` (K = 2), frames 1 and 32, ``engine.run``
  adapt  c_fxlms's ``Controller.adapt`` alone (filtered references, normalization and
         the per-sample updates) at K = 4 and 8, frame 32, timed between the ``drive``s
  update the update's inner loop (``kernels.axpy4_fwd``, K = 8, L = 160, a window sliding
         by one sample per sample) over the 64 distinct filtered-reference windows
         (80 KB: more than L1) and over 8 windows used for every k (10 KB: in L1)
  f32    c_fxlms on cabin8 with its filtered-reference history in float64 (the code) and
         in float32 (an experiment: the array swapped after the controller is built),
         alternated; then the two runs' errors over 60 s on room and cabin8

The file imports ``anc_core`` absolutely, so it also runs against another checkout's
package (``PYTHONPATH=OTHER/anc_core python -m anc_core.bench.cfxlms --part k8``)
for a side-by-side comparison of two versions of the kernels.
"""

from __future__ import annotations

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numba  # noqa: E402
import numpy as np  # noqa: E402

from anc_core import engine, kernels, metrics, pathsets, plant  # noqa: E402
from anc_core.bench import scale as bench_scale  # noqa: E402
from anc_core.controllers import ControllerConfig  # noqa: E402

LINEAR = ('dc_fxlms', 'c_fxlms', 'inverse_fxlms', 'wiener')


def part_k8(seconds: float, repeats: int):
    ps = bench_scale.cabin_set(8, 2000)
    for alg in LINEAR:
        r = bench_scale.measure(ps, alg, ControllerConfig(L=160), 1, seconds, repeats=repeats)
        print(f'cabin8 K=8 frame 1  {alg:<14} {r["rtf"]:7.1f}x real time  '
              f'{1e6 / (r["rtf"] * ps.fs):.3f} us/sample')


def part_room(seconds: float, repeats: int):
    ps = pathsets.builtin('room')
    sig = plant.make_signals(ps, 'white', int(seconds * ps.fs), seed=0)
    cfg = ControllerConfig(L=160, mu=2e-3)
    warm = plant.Signals(sig.x[:, :512], sig.d[:, :512], sig.eta[:, :512])
    for alg in LINEAR[:3]:
        for frame in (1, 32):
            engine.run(ps, alg, warm, cfg, frame_size=frame)
            walls = [engine.run(ps, alg, sig, cfg, frame_size=frame).wall_s
                     for _ in range(repeats)]
            print(f'room K=2 frame {frame:<3} {alg:<14} '
                  f'{seconds / statistics.median(walls):7.0f}x real time')


def part_adapt(seconds: float, repeats: int):
    for K in (4, 8):
        ps = bench_scale.cabin_set(K, 2000)
        n = int(seconds * ps.fs) // 32 * 32
        sig = plant.make_signals(ps, 'white', n, seed=0)
        cfg = ControllerConfig(L=160)
        ctrl = engine.make_controller('c_fxlms', ps, cfg, sig.x)
        e = sig.d  # any error signal: the update's cost does not depend on its values
        best = float('inf')
        for _ in range(repeats):
            ctrl.reset()
            t = 0.0
            for b in range(0, n, 32):
                ctrl.drive(sig.x[:, b:b + 32])
                t0 = time.perf_counter()
                ctrl.adapt(e[:, b:b + 32] * 1e-6)
                t += time.perf_counter() - t0
            best = min(best, t)
        L, Ls = cfg.L, ps.Ls
        print(f'adapt K={K}: {best / n * 1e6:.3f} us/sample for {K * K * (L + Ls)} '
              f'multiply-adds')


@numba.njit(cache=True)
def _updates(W, fb, g, T, distinct):
    K, _, L = W.shape
    HB = fb.shape[1]
    jf = HB - L
    for _ in range(T):
        jf = jf - 1 if jf > 0 else HB - L - 1  # the window slides as in fx_adapt
        for l in range(K):
            for k in range(0, K, 4):
                if distinct:
                    r0, r1, r2, r3 = (k * K + l, (k + 1) * K + l, (k + 2) * K + l,
                                      (k + 3) * K + l)
                else:
                    r0 = r1 = r2 = r3 = l
                kernels.axpy4_fwd(W, l, 0, g[k], g[k + 1], g[k + 2], g[k + 3], fb,
                                  r0, r1, r2, r3, jf, L)


def part_update(seconds: float, repeats: int):
    K, L = 8, 160
    T = int(seconds * 2000)
    fb = np.random.default_rng(0).standard_normal((K * K, kernels.buffer_size(L, 1)))
    g = np.full(K, 1e-9)
    for distinct, what in ((True, '64 distinct windows, 80 KB'),
                           (False, '8 windows, 10 KB')):
        W = np.zeros((K, 1, L))
        _updates(W, fb, g, 10, distinct)
        best = float('inf')
        for _ in range(repeats):
            t0 = time.perf_counter()
            _updates(W, fb, g, T, distinct)
            best = min(best, time.perf_counter() - t0)
        print(f'update loop K=8 L=160 over {what}: {best / T * 1e6:.3f} us/sample')


def part_f32(seconds: float, repeats: int):
    ps = bench_scale.cabin_set(8, 2000)
    cfg = ControllerConfig(L=160)
    n = int(seconds * ps.fs)
    sig = plant.make_signals(ps, 'white', n, seed=0)

    def run(dtype, ps_, sig_, cfg_):
        ctrl = engine.make_controller('c_fxlms', ps_, cfg_, sig_.x)
        ctrl.fb = ctrl.fb.astype(dtype)
        return engine.run(ps_, 'c_fxlms', sig_, cfg_, frame_size=1, controller=ctrl)

    walls = {np.float64: [], np.float32: []}
    for rep in range(repeats + 1):
        for dt in walls:
            w = run(dt, ps, sig, cfg).wall_s
            if rep:  # the first round compiles
                walls[dt].append(w / n * 1e6)
    for dt, v in walls.items():
        print(f'cabin8 c_fxlms frame 1, history {dt.__name__}: min {min(v):.3f}, '
              f'median {statistics.median(v):.3f} us/sample')
    for name, ps_, cfg_ in (('room', pathsets.builtin('room'), ControllerConfig(L=160, mu=2e-3)),
                            ('cabin8', ps, cfg)):
        m = 60 * ps_.fs
        sig_ = plant.make_signals(ps_, 'white', m, seed=0)
        e64 = run(np.float64, ps_, sig_, cfg_).e
        e32 = run(np.float32, ps_, sig_, cfg_).e
        tail = slice(m - m // 10, m)
        dnr = metrics.nr_db(sig_.d[:, tail], e32[:, tail]) - metrics.nr_db(sig_.d[:, tail],
                                                                           e64[:, tail])
        print(f'{name}: 60 s, max |e32 - e64| / max |e64| = '
              f'{np.max(np.abs(e32 - e64)) / np.max(np.abs(e64)):.2e}, NR over the last '
              f'10 % differs by at most {np.max(np.abs(dnr)):.4f} dB')


PARTS = {'k8': part_k8, 'room': part_room, 'adapt': part_adapt, 'update': part_update,
         'f32': part_f32}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='python -m anc_core.bench.cfxlms',
                                 description=__doc__.split('\n')[0])
    ap.add_argument('--part', choices=sorted(PARTS), action='append',
                    help='one part (repeatable); default: all')
    ap.add_argument('--seconds', type=float, default=2.0,
                    help='signal length of each timed run (room: 10x this)')
    ap.add_argument('--repeats', type=int, default=5)
    a = ap.parse_args(argv)
    if a.seconds <= 0 or a.repeats < 1:
        ap.error('--seconds must be > 0 and --repeats >= 1')
    for name in a.part or PARTS:
        secs = a.seconds * (10 if name == 'room' else 1)
        PARTS[name](secs, a.repeats)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
