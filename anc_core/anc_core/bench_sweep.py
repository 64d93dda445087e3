"""Sweep benchmark (part of ``make bench``): local speed-up of ``anc sweep`` on 2 workers
against 1 worker, and the per-cell overhead against the same run made directly.

The cells: c_fxlms on ``room``, white noise, frame size 2 (the engine's frame loop, a
couple of seconds of work per cell), 8 seeds; ``seconds`` per cell (60 by default).
"""

from __future__ import annotations

import statistics
import tempfile
import time

from . import sweep

TARGET_SPEEDUP = 1.7
TARGET_OVERHEAD = 0.05


def _spec(seconds: float, seeds: int) -> sweep.Spec:
    return sweep.Spec.from_dict({'axes': {'seed': list(range(seeds))},
                                 'fixed': {'paths': 'room', 'algorithm': 'c_fxlms',
                                           'noise': 'white', 'seconds': seconds,
                                           'frame_size': 2}})


def run(report: dict, seconds: float = 60.0, seeds: int = 8) -> bool:
    spec = _spec(seconds, seeds)
    cells = list(spec.cells())
    sweep.run_cell(dict(cells[0], seconds=1.0))  # warm the kernels' cache
    direct = []
    for c in cells[:3]:  # the same cells made directly in this process
        t0 = time.perf_counter()
        sweep.run_cell(c)
        direct.append(time.perf_counter() - t0)
    walls, rows = {}, {}
    for workers in (1, 2):
        with tempfile.TemporaryDirectory(prefix='anc-bench-sweep-') as d:
            t0 = time.perf_counter()
            sweep.run(spec, d, workers=workers, progress=False)
            walls[workers] = time.perf_counter() - t0
            rows[workers] = sweep.read_parquet(d)
    speedup = walls[1] / walls[2]
    in_worker = statistics.median(r['wall_s'] for r in rows[1])
    overhead_cell = in_worker / statistics.median(direct) - 1
    overhead_total = walls[1] / (len(cells) * statistics.median(direct)) - 1
    ok_speed = speedup >= TARGET_SPEEDUP
    ok_over = overhead_cell <= TARGET_OVERHEAD
    print(f'anc sweep, {len(cells)} cells of {seconds:g} s (c_fxlms, room, frame 2): '
          f'1 worker {walls[1]:.1f} s, 2 workers {walls[2]:.1f} s -> speed-up '
          f'{speedup:.2f}x (target >= {TARGET_SPEEDUP}x: {"met" if ok_speed else "NOT met"})')
    print(f'per-cell overhead: a cell in a worker {in_worker:.2f} s vs the same run made '
          f'directly {statistics.median(direct):.2f} s: {100 * overhead_cell:+.1f} % (target '
          f'<= {100 * TARGET_OVERHEAD:.0f} %: {"met" if ok_over else "NOT met"}); the whole '
          f'1-worker sweep, cluster start-up included: {100 * overhead_total:+.1f} %')
    report['sweep'] = {'cells': len(cells), 'seconds_per_cell': seconds,
                       'wall_1_worker_s': walls[1], 'wall_2_workers_s': walls[2],
                       'speedup': speedup, 'cell_in_worker_s': in_worker,
                       'cell_direct_s': statistics.median(direct),
                       'overhead_per_cell': overhead_cell,
                       'overhead_with_startup': overhead_total}
    return ok_speed and ok_over


if __name__ == '__main__':
    import sys
    rep: dict = {}
    sys.exit(0 if run(rep, seconds=float(sys.argv[1]) if len(sys.argv) > 1 else 60.0)
             else 1)
