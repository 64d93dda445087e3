"""``make bench``: speed of the controllers at the paper's setup, measured side by side.

Paper's setup: K = 2, Lp 128, Ls 32, L 160, fs 2000 Hz, 60 s of white noise on the
built-in room. Prints realtime factors (simulated s per wall s, median of runs) and the
ratio to a straightforward per-sample numpy CFxLMS loop timed in the same run, and checks
that the results are identical to it (max abs difference below 1e-9).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import time

import numpy as np

from . import engine, paths, plant, reference
from .controllers import ControllerConfig

TARGET_RATIO = 50.0
TARGET_RTF = 800.0


def _median_rtf(fn, seconds: float, repeats: int) -> float:
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        walls.append(time.perf_counter() - t0)
    return seconds / statistics.median(walls)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='anc-bench')
    ap.add_argument('--seconds', type=float, default=60.0)
    ap.add_argument('--repeats', type=int, default=5)
    ap.add_argument('--out', default='results/bench.json')
    a = ap.parse_args(argv)

    ps = paths.builtin('room')
    n = int(a.seconds * ps.fs)
    sig = plant.make_signals(ps, 'white', n, seed=0)
    cfg = ControllerConfig(L=160, mu=2e-3)
    # Warm-up: compile (or load the cached) kernels outside the timings.
    small = plant.Signals(sig.x[:, :512], sig.d[:, :512], sig.eta[:, :512])
    for alg in ('dc_fxlms', 'c_fxlms'):
        for fs_ in (1, 32):
            engine.run(ps, alg, small, cfg, frame_size=fs_)

    print(f'paper setup: K={ps.K} Lp={ps.Lp} Ls={ps.Ls} L={cfg.L} fs={ps.fs} '
          f'{a.seconds:g} s white noise, median of {a.repeats} runs')
    ref_out = []

    def numpy_loop():
        ref_out[:] = [reference.cfxlms_numpy(ps.primary, ps.secondary, ps.secondary, sig.x,
                                             sig.eta, cfg.L, cfg.mu)[0]]

    numpy_rtf = _median_rtf(numpy_loop, a.seconds, 3)
    e_ref = ref_out[0]
    rows = [{'what': 'numpy per-sample CFxLMS loop', 'frame': 1, 'rtf': numpy_rtf,
             'ratio': 1.0}]
    results = {}
    for alg in ('dc_fxlms', 'c_fxlms'):
        for fs_ in (1, 32):
            rtf = _median_rtf(lambda alg=alg, fs_=fs_: engine.run(ps, alg, sig, cfg,
                                                                  frame_size=fs_),
                              a.seconds, a.repeats)
            rows.append({'what': alg, 'frame': fs_, 'rtf': rtf, 'ratio': rtf / numpy_rtf})
            results[(alg, fs_)] = rtf
    res = engine.run(ps, 'c_fxlms', sig, cfg, frame_size=1)
    maxdiff = float(np.max(np.abs(res.e - e_ref)))

    print(f'{"implementation":<30} {"frame":>5} {"x realtime":>11} {"vs numpy":>9}')
    for r in rows:
        print(f'{r["what"]:<30} {r["frame"]:>5} {r["rtf"]:>11.0f} {r["ratio"]:>8.1f}x')
    ratio = results[('c_fxlms', 1)] / numpy_rtf
    ok_ratio = ratio >= TARGET_RATIO
    ok_rtf = results[('c_fxlms', 1)] >= TARGET_RTF
    ok_same = maxdiff < 1e-9
    print(f'c_fxlms frame 1 vs numpy loop: {ratio:.1f}x (target {TARGET_RATIO:g}x: '
          f'{"met" if ok_ratio else "NOT met"}), {results[("c_fxlms", 1)]:.0f}x real time '
          f'(target {TARGET_RTF:g}x: {"met" if ok_rtf else "NOT met"})')
    print(f'max |e_c_fxlms - e_numpy| = {maxdiff:.2e} (target < 1e-9: '
          f'{"met" if ok_same else "NOT met"})')
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({'rows': rows, 'c_fxlms_vs_numpy': ratio,
                               'max_abs_diff': maxdiff}, indent=1))
    return 0 if (ok_same and (ok_ratio or ok_rtf)) else 1


if __name__ == '__main__':
    raise SystemExit(main())
