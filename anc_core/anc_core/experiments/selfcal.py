"""Self-calibration: every controller with the exact, a stale and an identified
secondary-path model (``anc experiment selfcal``).

1. Identification: ``anc identify`` on ``room`` and ``room-far``, white and car noise
   present, the auxiliary noise 20 dB below the error at the loudest mic, for 1, 3 and
   10 s: the misalignment of every path against the plant.
2. Start-up: on each plant (``room``, ``room-far``, the jittered seats ``room~11`` ..
   ``room~13``, ``room`` with 1, 5 and 10 ms of device latency on every secondary path),
   white noise, every Fx controller and DecNet-LMS with the exact model (``paths``: the
   paper's known S), the stale one (the nominal ``room``: the calibration from before
   the seat moved or the device was added) and ``identify`` (measured at start-up with
   auxiliary noise, tracked online; DecNet trained on the measured model, c_fxlms driving
   until it lands). The graph's runtime (``engine.run_guarded``: guard, clip, back-offs)
   at frame 32; NR over the last 10 % of ``SECONDS``.
3. Change: the plant's secondary paths change at 35 s of 120 s (a jittered seat, 4
   samples of device latency, +6 dB); the stale model (``paths``: the controller keeps
   what it had) against ``identify`` (online tracking: change detection, mute,
   re-identification, rebuild). NR over time, the NR before the change, the NR the same
   controller reaches with the exact model of the changed plant (a session on it from the
   start), the time to be back within 3 dB of the NR before for good (and of the lower of
   the two: a controller that does worse on the new paths even when it knows them), the
   longest stretch louder than no control, and when a retrained DecNet landed.

Cells run on local worker processes (``anc_core.sweep.parallel_map``); a training in a
cell counts its measured wall time as session time (the swap lands that much later), so
a retraining's landing time is what this machine, with its cores busy, gives.
"""

from __future__ import annotations

import csv
import json
import pathlib

import numpy as np

from .. import engine, identify, metrics, pathsets, plant
from ..jsonio import json_safe, write_json
from ..paths import PathSet

CONTROLLERS = ('dc_fxlms', 'c_fxlms', 'inverse_fxlms', 'decnet_lms')
SEATS = (11, 12, 13)
LATENCIES_MS = (1.0, 5.0, 10.0)
SECONDS = 120.0
CHANGE_AT = 35.0
CHANGES = ('room~12', 'delay:4', 'gain:6')
FRAME = 32


def latency_set(ps: PathSet, ms: float) -> PathSet:
    """``ps`` with ``ms`` milliseconds more delay on every secondary path (a device)."""
    n = int(round(ms * 1e-3 * ps.fs))
    S = np.concatenate([np.zeros(ps.secondary.shape[:2] + (n,)), ps.secondary], axis=2)
    return PathSet(ps.primary, S, ps.fs, dict(ps.meta, name=f'{ps.name}+{ms:g}ms'))


def plants(quick: bool) -> dict[str, tuple[PathSet, PathSet | None]]:
    """name -> (plant, stale model or None when the plant is the nominal set)."""
    room = pathsets.builtin('room')
    out = {'room': (room, None), 'room-far': (pathsets.builtin('room-far'), None)}
    for s in SEATS[:1] if quick else SEATS:
        out[f'room~{s}'] = (pathsets.resolve(f'room~{s}'), room)
    for ms in LATENCIES_MS[:1] if quick else LATENCIES_MS:
        p = latency_set(room, ms)
        out[p.name] = (p, room)
    return out


def _threads():
    try:
        import torch
        torch.set_num_threads(1)
    except ImportError:
        pass


def _events(rt) -> list[dict]:
    return [ev.as_dict() for ev in rt.events
            if ev.kind in ('identified', 'change_detected', 'swap', 'guard_trip', 'hold',
                           'build_failed')]


def startup_cell(name: str, plant: PathSet, alg: str, mode: str, model, seconds: float,
                 seed: int) -> dict:
    """One start-up run; a failure is a row with its error."""
    _threads()
    row = {'plant': name, 'algorithm': alg, 'model': mode}
    try:
        with np.errstate(all='ignore'):
            res, rt = engine.run_guarded(plant, alg, None, frame_size=FRAME,
                                         secondary_model=model, seconds=seconds, seed=seed)
        nr = metrics.nr_db(res.d, res.e)
        loud = metrics.nr_db(res.d + res.eta, res.e)
        ev = _events(rt)
        ident = [e for e in ev if e['event'] == 'identified']
        row.update(nr_db=[round(float(v), 2) for v in nr], nr_db_mean=round(float(
            np.mean(nr)), 2), louder_than_off=bool(np.any(loud < -0.1)),
            guard_trips=int(rt.stats['guard_trips']), final=rt.ctrl.name if rt.ctrl else '-',
            misalignment_db=ident[0]['misalignment_db'] if ident else '',
            landed_s=_landing(ev, alg, plant.fs), error='')
    except Exception as exc:  # noqa: BLE001  (a row that says why, not a stop)
        row.update(nr_db=None, nr_db_mean=float('nan'), error=f'{type(exc).__name__}: {exc}')
    return row


def _landing(ev, alg: str, fs: int, after_frame: int = -1) -> float | None:
    """When the swap to ``alg`` after ``after_frame`` landed (s), or None."""
    for e in ev:
        if e['event'] == 'swap' and e['new'] == alg and int(e['frame']) > after_frame:
            return round(int(e['frame']) * FRAME / fs, 2)
    return None


def change_cell(change: str, alg: str, mode: str, seconds: float, at: float,
                seed: int) -> dict:
    _threads()
    room = pathsets.builtin('room')
    row = {'change': change, 'algorithm': alg, 'model': mode}
    try:
        with np.errstate(all='ignore'):
            res, rt = engine.run_guarded(room, alg, None, frame_size=FRAME,
                                         secondary_model=mode,
                                         secondary_change=f'{change}@{at:g}',
                                         seconds=seconds, seed=seed)
        t, nr = windowed_nr(res.d, res.e, room.fs, 0.5)
        before = _window_nr(res.d, res.e, room.fs, at - 5, at)
        ev = _events(rt)
        at_frame = int(at * room.fs / FRAME)
        exact_after = None
        if mode == 'identify':  # the reference: the exact model of the changed plant
            S2 = plant.parse_secondary_change(f'{change}@0', room).S
            moved = PathSet(room.primary, S2, room.fs, {'name': f'room, {change}'})
            with np.errstate(all='ignore'):
                ex, _ = engine.run_guarded(moved, alg, None, frame_size=FRAME,
                                           seconds=seconds, seed=seed)
            exact_after = round(float(np.mean(metrics.nr_db(ex.d, ex.e))), 2)
        ref = before if exact_after is None else min(before, exact_after)
        row.update(
            nr_before_db=round(before, 2),
            nr_end_db=round(float(np.mean(metrics.nr_db(res.d, res.e))), 2),
            nr_exact_after_db=exact_after,
            recovery_s=recovery_s(res.d, res.e, room.fs, at, before - 3.0),
            recovery_vs_exact_s=recovery_s(res.d, res.e, room.fs, at, ref - 3.0),
            louder_s=longest_louder_s(res.d + res.eta, res.e, room.fs),
            retrained_landed_after_s=None if alg != 'decnet_lms' or mode != 'identify' else
            _after(_landing(ev, alg, room.fs, at_frame), at),
            detected=any(e['event'] == 'change_detected' for e in ev),
            curve_t=[round(float(v), 2) for v in t], curve_nr=[round(float(v), 2) for v in nr],
            error='')
    except Exception as exc:  # noqa: BLE001
        row.update(error=f'{type(exc).__name__}: {exc}')
    return row


def _after(t, at):
    return None if t is None else round(t - at, 2)


def windowed_nr(d, e, fs, win_s):
    """NR of all mics together over consecutive windows of ``win_s``: (t_end, dB)."""
    w = int(round(win_s * fs))
    n = d.shape[1] // w * w
    dd = (d[:, :n] ** 2).reshape(d.shape[0], -1, w).sum(axis=(0, 2))
    ee = (e[:, :n] ** 2).reshape(e.shape[0], -1, w).sum(axis=(0, 2))
    return (np.arange(1, len(dd) + 1) * win_s, 10 * np.log10(np.maximum(dd, 1e-30)
                                                            / np.maximum(ee, 1e-30)))


def _window_nr(d, e, fs, a, b) -> float:
    sl = slice(int(a * fs), int(b * fs))
    return float(10 * np.log10(np.sum(d[:, sl] ** 2) / max(np.sum(e[:, sl] ** 2), 1e-30)))


def recovery_s(d, e, fs, at, floor) -> float | None:
    """Seconds after ``at`` from which every later 1-s window has NR >= ``floor``."""
    t, nr = windowed_nr(d, e, fs, 1.0)
    after = t > at
    bad = np.nonzero(after & (nr < floor))[0]
    if not len(bad):
        return 0.0
    last = bad[-1]
    if last == len(t) - 1:
        return None  # not back by the end
    return round(float(t[last] - at), 2)


def longest_louder_s(heard, e, fs, win_s: float = 0.25) -> float:
    """The longest run of ``win_s`` windows louder than what the mics hear without
    control (d + eta), any mic."""
    w = int(round(win_s * fs))
    n = e.shape[1] // w * w
    hh = (heard[:, :n] ** 2).reshape(heard.shape[0], -1, w).sum(axis=2)
    ee = (e[:, :n] ** 2).reshape(e.shape[0], -1, w).sum(axis=2)
    louder = np.any(ee > hh * 10 ** 0.01, axis=0)  # 0.1 dB of tolerance
    best = run = 0
    for v in louder:
        run = run + 1 if v else 0
        best = max(best, run)
    return round(best * win_s, 2)


def identification_table(quick: bool) -> list[dict]:
    rows = []
    for name in ('room',) if quick else ('room', 'room-far'):
        ps = pathsets.builtin(name)
        for kind in ('white', 'car'):
            for sec in (3.0,) if quick else (1.0, 3.0, 10.0):
                _, ev, mis = identify.identify_offline(ps, kind, sec, seed=1)
                rows.append({'plant': name, 'noise': kind, 'seconds': sec,
                             'worst_misalignment_db': round(float(mis.max()), 1),
                             'misalignment_db': np.round(mis, 1).ravel().tolist(),
                             'snr_db': ev.snr_db})
    return rows


def run(out, quick: bool = False, workers: int | None = None,
        algorithms: tuple = CONTROLLERS, progress: bool = True) -> dict:
    from ..sweep import parallel_map

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seconds = 40.0 if quick else SECONDS
    at = 15.0 if quick else CHANGE_AT
    changes = CHANGES[1:2] if quick else CHANGES
    ident = identification_table(quick)
    cells = []
    for name, (plant_ps, stale) in plants(quick).items():
        for alg in algorithms:
            cells.append((name, plant_ps, alg, 'paths', 'paths', seconds, 0))
            if stale is not None:
                cells.append((name, plant_ps, alg, 'stale', stale, seconds, 0))
            cells.append((name, plant_ps, alg, 'identify', 'identify', seconds, 0))
    startup = parallel_map(startup_cell, cells, workers, progress, 'selfcal: start-up')
    ccells = [(ch, alg, mode, seconds, at, 0) for ch in changes for alg in algorithms
              for mode in ('paths', 'identify')]
    change = parallel_map(change_cell, ccells, workers, progress, 'selfcal: change')
    summary = {'frame': FRAME, 'seconds': seconds, 'change_at_s': at,
               'identification': ident, 'startup': startup,
               'change': [{k: v for k, v in r.items() if not k.startswith('curve')}
                          for r in change]}
    write_json(out / 'selfcal.json', json_safe(summary))
    _csv(out / 'identification.csv', ident)
    _csv(out / 'startup.csv', startup)
    _csv(out / 'change.csv', summary['change'])
    _plot_startup(startup, out / 'selfcal_startup.png')
    _plot_change(change, at, out / 'selfcal_change.png')
    (out / 'curves.json').write_text(json.dumps(
        [{k: r.get(k) for k in ('change', 'algorithm', 'model', 'curve_t', 'curve_nr')}
         for r in change]))
    return summary


def _csv(path, rows):
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, 'w', newline='') as f:
        w = csv.DictWriter(f, keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: json.dumps(v) if isinstance(v, (list, dict)) else v
                        for k, v in r.items()})


def _plot_startup(rows, png):
    from ..plotting import pyplot
    plt = pyplot()
    names = list(dict.fromkeys(r['plant'] for r in rows))
    algs = list(dict.fromkeys(r['algorithm'] for r in rows))
    modes = ('paths', 'stale', 'identify')
    fig, axes = plt.subplots(1, len(algs), figsize=(4 * len(algs), 4.2), sharey=True)
    axes = np.atleast_1d(axes)
    for ax, alg in zip(axes, algs, strict=True):
        x = np.arange(len(names))
        for i, m in enumerate(modes):
            v = [next((r['nr_db_mean'] for r in rows if r['plant'] == n and
                       r['algorithm'] == alg and r['model'] == m), np.nan) for n in names]
            ax.bar(x + (i - 1) * 0.27, np.clip(np.nan_to_num(v, nan=0.0), -10, None), 0.27,
                   label={'paths': 'exact (known S)', 'stale': 'stale (nominal room)',
                          'identify': 'identified'}[m])
        ax.axhline(0, color='k', lw=0.8)
        ax.set_xticks(x, names, rotation=45, ha='right', fontsize=8)
        ax.set_title(alg)
        ax.grid(axis='y', alpha=0.3)
    axes[0].set_ylabel('NR, last 10 % (dB; clipped at -10)')
    axes[0].legend(fontsize=8)
    fig.suptitle('Start-up: exact, stale and identified secondary-path models (white noise)')
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def _plot_change(rows, at, png):
    from ..plotting import pyplot
    plt = pyplot()
    changes = list(dict.fromkeys(r['change'] for r in rows))
    fig, axes = plt.subplots(len(changes), 1, figsize=(10, 3.2 * len(changes)),
                             squeeze=False)
    colors = dict(zip(CONTROLLERS, ('C0', 'C1', 'C2', 'C3'), strict=True))
    for ax, ch in zip(axes[:, 0], changes, strict=True):
        for r in rows:
            if r['change'] != ch or r.get('error'):
                continue
            ax.plot(r['curve_t'], np.clip(r['curve_nr'], -20, None),
                    color=colors.get(r['algorithm'], 'k'),
                    ls='-' if r['model'] == 'identify' else ':',
                    label=f'{r["algorithm"]} ({r["model"]})')
        ax.axvline(at, color='k', lw=0.8)
        ax.axhline(0, color='k', lw=0.5)
        ax.set_title(f'secondary paths change at {at:g} s: {ch}')
        ax.set_ylabel('NR, 0.5-s windows (dB)')
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel('time (s)')
    axes[0, 0].legend(fontsize=7, ncol=4)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


__all__ = ['run', 'latency_set', 'windowed_nr', 'recovery_s', 'longest_louder_s']
