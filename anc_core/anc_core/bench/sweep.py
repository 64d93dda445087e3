"""Sweep benchmark (part of ``make bench``): local speed-up of ``anc sweep`` on 2 workers
against 1 worker, and the per-cell overhead against the same run made directly.

The cells: decnet_lms on ``room`` (its defaults), white noise, frame size 1 (``anc run``'s
default: the fused compiled loop, about 1 s of work per 60 s of session). Speed-up: 8 cells
of ``speed_seconds`` (480) each, cluster start-up included; overhead: the median cell's
wall time in a worker (8 cells of 60 s) against the same run made directly in a process
with one BLAS thread, as a worker has.

Frame loops in Python (frame sizes >= 8 with DecNet) run slower inside a Dask worker than
in a plain process (measured: decnet_lms at frame 32, 30-45x against 62-76x real time): the
worker's event-loop thread shares the interpreter; the fused frame-1 loop releases it.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

from .. import sweep

TARGET_SPEEDUP = 1.7
TARGET_OVERHEAD = 0.05


def _spec(seconds: float, seeds: int, frame: int = 1) -> sweep.Spec:
    return sweep.Spec.from_dict({'axes': {'seed': list(range(seeds))},
                                 'fixed': {'paths': 'room', 'algorithm': 'decnet_lms',
                                           'noise': 'white', 'seconds': seconds,
                                           'frame_size': frame}})


def _sweep_wall(spec, workers):
    with tempfile.TemporaryDirectory(prefix='anc-bench-sweep-') as d:
        t0 = time.perf_counter()
        sweep.run(spec, d, workers=workers, progress=False)
        wall = time.perf_counter() - t0
        return wall, sweep.read_parquet(d)


def run(report: dict, seconds: float = 60.0, speed_seconds: float = 480.0,
        seeds: int = 8) -> bool:
    small = _spec(seconds, 8)
    sweep.run_cell(dict(next(small.cells()), seconds=1.0))  # train / cache the model
    # The same 60-s cells made directly, in a process with one BLAS thread as a worker has
    # (a warm-up cell first, as a worker's first cell warms it).
    env = dict(os.environ, OPENBLAS_NUM_THREADS='1', OMP_NUM_THREADS='1')
    out = subprocess.run([sys.executable, '-m', 'anc_core.bench.sweep', '--direct',
                          str(seconds)], env=env, capture_output=True, text=True, check=True)
    direct = json.loads(out.stdout.strip().splitlines()[-1])
    _, rows_small = _sweep_wall(small, 1)
    in_worker = statistics.median(r['wall_s'] for r in rows_small)
    overhead_cell = in_worker / statistics.median(direct) - 1
    big = _spec(speed_seconds, seeds)
    walls = {w: _sweep_wall(big, w)[0] for w in (1, 2)}
    speedup = walls[1] / walls[2]
    ok_speed = speedup >= TARGET_SPEEDUP
    ok_over = overhead_cell <= TARGET_OVERHEAD
    print(f'anc sweep, {seeds} cells of {speed_seconds:g} s (decnet_lms, room, frame 1): '
          f'1 worker {walls[1]:.1f} s, 2 workers {walls[2]:.1f} s (cluster start-up '
          f'included) -> speed-up {speedup:.2f}x (target >= {TARGET_SPEEDUP}x: '
          f'{"met" if ok_speed else "NOT met"})')
    print(f'per-cell overhead on {seconds:g}-s cells: in a worker {in_worker:.2f} s vs the '
          f'same run made directly {statistics.median(direct):.2f} s: '
          f'{100 * overhead_cell:+.1f} % (target <= {100 * TARGET_OVERHEAD:.0f} %: '
          f'{"met" if ok_over else "NOT met"})')
    report['sweep'] = {'cells': seeds, 'speed_seconds_per_cell': speed_seconds,
                       'wall_1_worker_s': walls[1], 'wall_2_workers_s': walls[2],
                       'speedup': speedup, 'overhead_cell_seconds': seconds,
                       'cell_in_worker_s': in_worker,
                       'cell_direct_s': statistics.median(direct),
                       'overhead_per_cell': overhead_cell}
    return ok_speed and ok_over


def _direct(seconds: float) -> list[float]:
    cells = list(_spec(seconds, 4).cells())
    sweep.run_cell(cells[-1])  # warm-up
    walls = []
    for c in cells[:3]:
        t0 = time.perf_counter()
        sweep.run_cell(c)
        walls.append(time.perf_counter() - t0)
    return walls


if __name__ == '__main__':
    if sys.argv[1:2] == ['--direct']:
        print(json.dumps(_direct(float(sys.argv[2]))))
        sys.exit(0)
    rep: dict = {}
    sys.exit(0 if run(rep, seconds=float(sys.argv[1]) if len(sys.argv) > 1 else 60.0)
             else 1)
