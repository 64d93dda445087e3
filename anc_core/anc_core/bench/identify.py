"""``make bench``: what the self-calibration costs, measured side by side in one run.

1. The graph's lockstep session (``engine.run_guarded``, c_fxlms, room, frame 32) with the
   known model and with ``identify``, alternated, median of ``repeats``: the real-time
   factors and the identification's cost per frame against the frame period (target:
   below 20 % of it, so that it fits a realtime frame beside the controller).
2. The longest single step of the estimator (a solve of the joint least squares with its
   taps' variance, the equations formed), median and worst of 30, against the frame period
   (target: below 20 % at K = 2), at K = 2 (`room`) and K = 8 (`cabin8`), and the
   tracking's share of one core there; and the identify session's speed over the known
   model's (target: at least half).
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

from .. import engine, identify, paths, pathsets, plant

TARGET_FRAME_FRACTION = 0.2
TARGET_RETRAIN_S = 60.0


def _session(mode: str, seconds: float, name: str = 'room') -> float:
    ps = pathsets.builtin(name)
    t0 = time.perf_counter()
    engine.run_guarded(ps, 'c_fxlms', None, frame_size=32, secondary_model=mode,
                       seconds=seconds, seed=0)
    return time.perf_counter() - t0


def run(report: dict, seconds: float = 30.0, repeats: int = 3, retrain: bool = True) -> bool:
    ps = pathsets.builtin('room')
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
    ratio = med['paths'] / med['identify']
    print(f'  identify runs at {ratio:.2f} of the known model\'s speed (target >= 0.5: '
          f'{"met" if ratio >= 0.5 else "NOT met"})')
    report['selfcal'] = {'seconds': seconds, 'repeats': repeats, 'walls_s': walls,
                         'added_ms_per_frame': added * 1e3, 'period_ms': period * 1e3,
                         'speed_vs_known': ratio, 'met_frame': ok_frame}
    ok = ok_frame
    for name in ('room', 'cabin8'):
        ok &= _solves(name, report, period, seconds if name == 'room' else seconds / 3)
    return ok and (not retrain or _retrain(report))


def _solves(name: str, report: dict, period: float, seconds: float) -> bool:
    """The estimator of set ``name``: one solve (its normal equations already formed;
    with the taps' variance, as tracking asks for it), median and worst of 30, against the
    frame period; and the tracking's share of one core (the identify session's wall time
    over the known model's, per second of session)."""
    ps = pathsets.builtin(name)
    cfg = identify.IdentifyConfig()
    est = identify.JointLS(ps.K, ps.R, cfg.secondary_taps(ps.fs), cfg.primary_length(ps.fs))
    rng = np.random.default_rng(0)
    n = 4096
    x, u = rng.standard_normal((ps.R, n)), rng.standard_normal((ps.K, n))
    e = plant.StreamingFIR(ps.secondary)(u) + plant.StreamingFIR(ps.primary)(x)
    est.update(x, u, e)
    _ = est.G  # the equations formed (waits for the solve thread)
    solves = []
    for _ in range(30):
        t0 = time.perf_counter()
        est.solve_later().result()
        solves.append(time.perf_counter() - t0)
    worst = max(solves)
    ok = worst < TARGET_FRAME_FRACTION * period or ps.K > 2
    _session('identify', 2.0, name)  # warm-up
    share = (_session('identify', seconds, name) - _session('paths', seconds, name)) / seconds
    print(f'  {name} (K = {ps.K}): one solve with the variance ({est.M} unknowns): median '
          f'{statistics.median(solves) * 1e3:.2f} ms, worst {worst * 1e3:.2f} ms = '
          f'{worst / period:.1%} of the period' + (
              f' (target < {TARGET_FRAME_FRACTION:.0%}: {"met" if ok else "NOT met"})'
              if ps.K == 2 else '') + f'; tracking takes {share:.1%} of one core')
    report['selfcal'][f'solve_{name}'] = {
        'unknowns': est.M, 'solve_ms_median': statistics.median(solves) * 1e3,
        'solve_ms_worst': worst * 1e3, 'core_share': share, 'met_solve': ok}
    return ok


def _retrain(report: dict) -> bool:
    import torch

    from ..decnet import config, train

    torch.set_num_threads(1)
    room = pathsets.builtin('room')
    seat = pathsets.builtin('room', seed=12)  # the listener moved: room's P, the seat's S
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
