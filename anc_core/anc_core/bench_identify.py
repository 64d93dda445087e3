"""``make bench``: what the self-calibration costs, measured side by side in one run.

1. The graph's lockstep session (``engine.run_guarded``, c_fxlms, room, frame 32) with the
   known model and with ``identify``, alternated, median of ``repeats``: the real-time
   factors and the identification's cost per frame against the frame period (target:
   below 20 % of it, so that it fits a realtime frame beside the controller).
2. The longest single step of the estimator (a solve of the joint least squares), median
   and worst of 30, against the frame period (target: below 20 %).
3. DecNet retrained after the secondary paths changed (room's listener moved to the
   jittered seat 12), from the linear initialization and warm-started from room's
   network (which it starts from only where that decouples the new paths better), in one
   torch thread as the training process runs it: wall time and validation loss of each
   (target: the warm-started retraining within 60 s).
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from . import engine, identify, paths, plant

TARGET_FRAME_FRACTION = 0.2
TARGET_RETRAIN_S = 60.0


def _session(mode: str, seconds: float) -> float:
    ps = paths.builtin('room')
    t0 = time.perf_counter()
    engine.run_guarded(ps, 'c_fxlms', None, frame_size=32, secondary_model=mode,
                       seconds=seconds, seed=0)
    return time.perf_counter() - t0


def run(report: dict, seconds: float = 30.0, repeats: int = 3, retrain: bool = True) -> bool:
    ps = paths.builtin('room')
    N = 32
    period = N / ps.fs
    _session('identify', 4.0)  # warm-up (kernels)
    walls = {'paths': [], 'identify': []}
    for _ in range(repeats):
        for mode in walls:
            walls[mode].append(_session(mode, seconds))
    med = {k: statistics.median(v) for k, v in walls.items()}
    frames = seconds * ps.fs / N
    added = (med['identify'] - med['paths']) / frames
    ok_frame = added < TARGET_FRAME_FRACTION * period
    print(f'self-calibration, lockstep c_fxlms on room, {seconds:g} s, frame {N}, '
          f'alternated, median of {repeats}:')
    print(f'  known model {seconds / med["paths"]:7.1f}x real time, identify '
          f'{seconds / med["identify"]:7.1f}x; identification {added * 1e3:.3f} ms per frame '
          f'= {added / period:.1%} of the {period * 1e3:g}-ms period (target < '
          f'{TARGET_FRAME_FRACTION:.0%}: {"met" if ok_frame else "NOT met"})')
    # the longest step: one solve of the joint estimate
    cfg = identify.IdentifyConfig()
    est = identify.JointLS(ps.K, ps.R, cfg.secondary_taps(ps.fs), cfg.primary_length(ps.fs))
    rng = np.random.default_rng(0)
    n = 4096
    x, u = rng.standard_normal((ps.R, n)), rng.standard_normal((ps.K, n))
    e = plant.StreamingFIR(ps.secondary)(u) + plant.StreamingFIR(ps.primary)(x)
    est.update(x, u, e)
    solves = []
    for _ in range(30):
        t0 = time.perf_counter()
        est.solve()
        solves.append(time.perf_counter() - t0)
    worst = max(solves)
    ok_solve = worst < TARGET_FRAME_FRACTION * period
    print(f'  one solve ({est.M} unknowns): median {statistics.median(solves) * 1e3:.2f} ms, '
          f'worst {worst * 1e3:.2f} ms = {worst / period:.1%} of the period (target < '
          f'{TARGET_FRAME_FRACTION:.0%}: {"met" if ok_solve else "NOT met"})')
    report['selfcal'] = {'seconds': seconds, 'repeats': repeats, 'walls_s': walls,
                         'added_ms_per_frame': added * 1e3, 'period_ms': period * 1e3,
                         'solve_ms_median': statistics.median(solves) * 1e3,
                         'solve_ms_worst': worst * 1e3, 'met_frame': ok_frame,
                         'met_solve': ok_solve}
    ok = ok_frame and ok_solve
    if retrain:
        ok &= _retrain(report)
    return ok


def _retrain(report: dict) -> bool:
    import torch

    from .decnet import config, train

    torch.set_num_threads(1)
    room = paths.builtin('room')
    seat = paths.builtin('room', seed=12)  # the listener moved: room's P, the seat's S
    moved = paths.PathSet(room.primary, seat.secondary, room.fs, {'name': 'room, seat 12'})
    base = train.ensure(room, progress=False)  # the network in use before the change
    dcfg = config.default_config(moved)
    rows = {}
    for label, warm in (('linear init', None), ('warm start', str(base))):
        t0 = time.perf_counter()
        _, info = train.train(moved, dcfg, progress=False, warm_from=warm)
        rows[label] = {'seconds': time.perf_counter() - t0, 'val_db': info['best_val_db'],
                       'init_val_db': info['init_val_db'], 'init': info['init'],
                       'epochs': info['epochs_run']}
    warm = rows['warm start']
    ok = warm['seconds'] <= TARGET_RETRAIN_S
    print('  DecNet retrained after the listener moved to seat 12 (1 torch thread):')
    for label, r in rows.items():
        print(f'    {label:<12} {r["seconds"]:6.1f} s, {r["epochs"]} epochs, validation '
              f'{r["init_val_db"]:.2f} -> {r["val_db"]:.2f} dB (started from {r["init"]})')
    print(f'  warm-started retraining {warm["seconds"]:.1f} s (target <= '
          f'{TARGET_RETRAIN_S:g} s: {"met" if ok else "NOT met"})')
    report['selfcal']['retrain'] = rows
    report['selfcal']['met_retrain'] = ok
    return ok
