"""``anc experiment nonlinear``: every controller against saturating loudspeakers.

The plant's loudspeakers play c SEF(u / c) (:mod:`anc_core.loudspeaker`) before the linear
paths. For each set (``room``, ``room-far``, ``cabin4``) and noise (white, car), every
controller runs at its defaults (L = 160, frame 32 as in the graph, the curve known: the
paper's known-plant assumption extended) on the same signals, for eta^2 in
:data:`ETA2` at the reference level (c = u_ref, the set's required drive for a
unit-variance reference, the same for both noises), and at eta^2 = 0.5 over drive levels
:data:`LEVELS` x u_ref (c = u_ref / level: 0.1x sits far below the knee, 2x far above it).
Beside them: ``oracle_inverse`` (c_fxlms with the exact inverse of the curve before the
loudspeaker: what a memoryless nonlinear controller can reach), ``decnet_lms:linear`` (the
DecNet trained for the linear paths, told nothing of the curve) and the Wiener controller
on the *linear* plant of the same paths (a reference line: what the linear paths allow).

Per session: the NR over the last 10 % (power mean over the microphones), the steady EMSE
(mean of (e - eta)^2 over the last 10 %), where the drive sat against the curve (RMS(u) /
(eta c) and the peak against the loudspeaker's largest output), the multiply-adds per
sample. The claim is judged at eta^2 = 5 and 3: the fraction of the gap between c_fxlms and
the oracle inverse that decnet_lms recovers (target 75 %), and decnet_lms against the best
nonlinear baseline. Networks are trained (and cached) before the runs, each through its
curve.

``literature`` (``--part literature``): the single-channel trend of Zhang and Wang (Deep
ANC, 2021, Table 1: FxLMS loses 2.2-4.2 dB of NMSE from linear to eta^2 = 0.1, THF-FxLMS
stays within 0.3 dB of linear FxLMS), on one channel of ``room`` over drive levels, so the
level at which it holds is found rather than assumed.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import time

import numpy as np

from .. import controllers, engine, loudspeaker, metrics, paths, pathsets, plant
from ..controllers import ControllerConfig
from ..controllers.decoupled import PAPER_FORM
from ..jsonio import write_json

SETS = ('room', 'room-far', 'cabin4')
NOISES = ('white', 'car')
ETA2 = (math.inf, 10.0, 5.0, 3.0, 2.0, 1.0, 0.5, 0.1)
LEVELS = (0.1, 0.2, 0.5, 1.0, 2.0)
LEVEL_ETA2 = 0.5
METHODS = ('off', 'dc_fxlms', 'c_fxlms', 'inverse_fxlms', 'thf_fxlms', 'flann_fxlms',
           'vfxlms', 'deep_manc', 'decnet_lms', 'decnet_lms:through', 'decnet_lms:linear',
           'oracle_inverse')
BASELINES = ('thf_fxlms', 'flann_fxlms', 'vfxlms')
# method variants: the curve unknown to the controller (DecNet trained for the linear
# paths), and DecNet without the exact inverse after it (trained through the curve itself)
VARIANTS = (('decnet_lms', 'linear'), ('decnet_lms', 'through'))
# Deep MANC trains for minutes per curve (docs/cabin.md: 18 min on the cabin), so it runs
# where the claim and the trend are read, on the two-seat sets, not over the level sweep
DEEP_MANC_SETS = ('room', 'room-far')
DEEP_MANC_ETA2 = (math.inf, 5.0, 3.0, 1.0)
# session length per set (s): the cabin's FxLMS pair needs 56-97 s to converge at K = 4
SET_SECONDS = {'cabin4': 120.0}
CLAIM_ETA2 = (5.0, 3.0)
CLAIM_SETS = ('room', 'room-far')
FRAME = 32
TAIL = 0.1
COLORS = {'wiener': 'k', 'dc_fxlms': 'tab:blue', 'c_fxlms': 'tab:orange',
          'inverse_fxlms': 'tab:green', 'decnet_lms': 'tab:red', 'deep_manc': 'tab:purple',
          'thf_fxlms': 'tab:brown', 'flann_fxlms': 'tab:pink', 'vfxlms': 'tab:olive',
          'oracle_inverse': 'tab:gray', 'decnet_lms:linear': 'salmon',
          'decnet_lms:through': 'darkred', 'off': 'tab:cyan'}


def curve_spec(set_name: str, eta2: float, level: float = 1.0) -> str:
    """The absolute spec of SEF eta^2 at ``level`` x u_ref on ``set_name`` (u_ref: the set's
    required drive for a unit-variance reference): the same curve for every noise."""
    if math.isinf(eta2):
        return ''
    u_ref = loudspeaker.reference_drive(pathsets.resolve(set_name))
    return loudspeaker.parse(f'sef:{eta2!r}').resolved(u_ref / level).absolute_spec()


def _algorithm(method: str) -> tuple[str, bool]:
    """(registered algorithm, whether it knows the curve)."""
    alg, _, how = method.partition(':')
    return alg, how != 'linear'


def _config(method: str) -> ControllerConfig:
    """``:through``: no exact inverse after the decoupler (DecNet trained through the
    curve itself). The decoupled controllers in the paper's form (a decoupler to a delay,
    Eq. (18)), as this experiment measures the paper's method."""
    return ControllerConfig(speaker_inverse=method.partition(':')[2] != 'through',
                            **PAPER_FORM)


def decoupling_at_session(ps, method: str, sig, spec: str) -> dict:
    """The decoupler's error through what its output meets (the curve, or the range after
    the exact inverse) at the session's level: all inputs at once, the direct paths and the
    crosstalk one at a time, dB against the input (:func:`anc_core.decnet.report.
    decoupling_report`)."""
    from ..controllers.decoupled import played_curve
    from ..decnet.report import decoupling_report

    alg, known = _algorithm(method)
    cfg = _config(method)
    curve = engine.resolve_loudspeaker(spec, ps, sig.x)
    ctrl = engine.make_controller(alg, ps, cfg, sig.x,
                                  loudspeaker=curve if known and not curve.linear else None)
    # what the plant does after the decoupler (the curve, or the range after the inverse
    # where the controller applies it): the mics hear S * that
    played = played_curve(cfg, curve) if known else curve
    if played is None or played.linear:
        rep = decoupling_report(ctrl.decoupler, ps)
        rep['joint_residual_db'] = rep['direct_residual_db']
    else:
        rep = decoupling_report(ctrl.decoupler, ps, curve=played)
    return {k: rep[k] for k in ('direct_residual_db', 'crosstalk_db', 'joint_residual_db')}


def cell(set_name: str, noise: str, method: str, eta2: float, level: float, seconds: float,
         seed: int) -> dict:
    """One controller on one set, noise and curve: its figures and its EMSE curve."""
    ps = pathsets.resolve(set_name)
    sig = plant.make_signals(ps, noise, int(seconds * ps.fs), seed)
    spec = curve_spec(set_name, eta2, level)
    alg, known = _algorithm(method)
    if alg == 'wiener':
        spec = ''  # the linear plant's bound: a reference line
    t0 = time.perf_counter()
    row = {'set': set_name, 'noise': noise, 'method': method, 'eta2': eta2, 'level': level,
           'loudspeaker': spec}
    try:
        with np.errstate(all='ignore'):
            res = engine.run(ps, alg, sig, _config(method), frame_size=FRAME,
                             loudspeaker=spec, known_loudspeaker=known)
            dec = (decoupling_at_session(ps, method, sig, spec) if alg == 'decnet_lms'
                   else None)
    except (controllers.ControllerError, ValueError) as exc:
        return {**row, 'error': f'{type(exc).__name__}: {exc}'}
    t, v = metrics.emse_linear(res.e, res.eta, ps.fs)
    finite = bool(np.all(np.isfinite(res.e)))
    n = res.e.shape[1]
    a = int(round(n * (1 - TAIL)))
    d_all, e_all = res.d.reshape(1, -1, order='F'), res.e.reshape(1, -1, order='F')
    nr = float(metrics.nr_db(d_all, e_all, TAIL)[0]) if finite else float('nan')
    quiet = float(np.mean((res.d[:, a:] + res.eta[:, a:]) ** 2))
    ratio = res.loudspeaker.drive_ratio(res.u[:, a:]) if finite else {}
    return {**row, 'error': None, 'nr_db': round(nr, 3),
            'nr_mic_db': np.round(metrics.nr_db(res.d, res.e, TAIL), 2).tolist(),
            'emse_steady_db': round(float(metrics.db(np.mean((res.e[:, a:]
                                                              - res.eta[:, a:]) ** 2))), 2),
            'louder_than_off': (not finite) or bool(np.mean(res.e[:, a:] ** 2) > quiet),
            'finite': finite, 'u_ref': loudspeaker.reference_drive(ps),
            'rms_over_knee': round(ratio.get('rms_over_knee', float('nan')), 3),
            'peak_over_max': round(ratio.get('peak_over_max', float('nan')), 3),
            'drive_rms': ratio.get('drive_rms'),
            'macs_per_sample': int(res.macs_per_sample),
            'realtime_factor': round(float(res.realtime_factor), 1),
            'decoupling_db': dec,
            'wall_s': round(time.perf_counter() - t0, 2),
            'curve_t': t[::10].tolist(), 'curve_db': np.round(metrics.db(v[::10]), 2).tolist()}


def grid(sets, noises, eta2s, levels, methods) -> list[tuple]:
    """(set, noise, method, eta2, level) of every session: the eta^2 sweep at the reference
    level, the level sweep at LEVEL_ETA2, and the linear Wiener line once per set and
    noise."""
    cells = []
    for s in sets:
        for nz in noises:
            cells.append((s, nz, 'wiener', math.inf, 1.0))
            for m in methods:
                if m == 'deep_manc' and s not in DEEP_MANC_SETS:
                    continue
                for e2 in eta2s:
                    if (m == 'oracle_inverse' and math.isinf(e2)) or (
                            m == 'deep_manc' and e2 not in DEEP_MANC_ETA2):
                        continue
                    cells.append((s, nz, m, e2, 1.0))
                for lv in levels:
                    if m == 'deep_manc':
                        continue
                    if not (lv == 1.0 and LEVEL_ETA2 in eta2s):
                        cells.append((s, nz, m, LEVEL_ETA2, lv))
    return cells


def set_seconds(set_name: str, seconds: float, quick: bool) -> float:
    """A set's session length: ``seconds``, or on a set of SET_SECONDS its own (unless
    quick)."""
    return seconds if quick else max(seconds, SET_SECONDS.get(set_name, 0.0))


def prepare(cells, seconds, seed: int, progress: bool = True):
    """Train (and cache) every network the sessions load, each through its own curve at
    the level of its session's reference, here and once: the sessions then only load
    them."""
    from ..progress import progress_bar

    need = sorted({(s, nz, m, e2, lv) for s, nz, m, e2, lv in cells
                   if _algorithm(m)[0] in ('decnet_lms', 'deep_manc')})
    levels = {}
    for s, nz, m, e2, lv in progress_bar(need, desc='nonlinear: networks',
                                         disable=not progress):
        alg, known = _algorithm(m)
        ps = pathsets.resolve(s)
        if (s, nz) not in levels:
            x = plant.make_signals(ps, nz, int(seconds[s] * ps.fs), seed).x
            levels[s, nz] = np.sqrt(np.mean(x ** 2, axis=1))
        curve = loudspeaker.parse(curve_spec(s, e2, lv) if known else '')
        controllers.REGISTRY[alg].prepare(_config(m), ps, None if curve.linear else curve,
                                          levels[s, nz])


def run(out, quick: bool = False, seconds: float | None = None, seed: int = 0, sets=SETS,
        noises=NOISES, eta2s=ETA2, levels=LEVELS, methods=METHODS,
        workers: int | None = None, progress: bool = True) -> dict:
    from ..sweep import parallel_map

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seconds = float(seconds or (10.0 if quick else 30.0))
    methods = [m for m in methods if _algorithm(m)[0] in controllers.REGISTRY]
    cells = grid(sets, noises, eta2s, levels, methods)
    t0 = time.perf_counter()
    per_set = {s: set_seconds(s, seconds, quick) for s in sets}
    prepare(cells, per_set, seed, progress)
    t_train = time.perf_counter() - t0
    got = parallel_map(cell, [(*c, per_set[c[0]], seed) for c in cells], workers, progress,
                       'nonlinear: sessions')
    summary = summarize(got, seconds, seed)
    summary['seconds_by_set'] = per_set
    summary['wall_s'] = {'training': round(t_train, 1),
                         'sessions': round(time.perf_counter() - t0 - t_train, 1)}
    write_json(out / 'nonlinear_summary.json', summary)
    write_json(out / 'nonlinear_sessions.json', [{k: v for k, v in g.items()
                                                  if not k.startswith('curve_')}
                                                 for g in got])
    (out / 'nonlinear_table.md').write_text(table_md(summary))
    plot(summary, got, out)
    return summary


def _key(e2: float) -> str:
    return 'inf' if math.isinf(e2) else f'{e2:g}'


def summarize(got: list[dict], seconds: float, seed: int) -> dict:
    summary = {'seconds': seconds, 'seed': seed, 'frame': FRAME, 'level_eta2': LEVEL_ETA2,
               'cases': {}, 'errors': [g for g in got if g.get('error')]}
    for g in got:
        if g.get('error'):
            continue
        case = summary['cases'].setdefault(f'{g["set"]}/{g["noise"]}', {
            'u_ref': None, 'wiener_linear_nr_db': None, 'eta2': {}, 'level': {}})
        if g['method'] == 'wiener':
            case['wiener_linear_nr_db'] = g['nr_db']
            continue
        case['u_ref'] = case['u_ref'] or g['u_ref']
        entry = {k: g[k] for k in ('nr_db', 'emse_steady_db', 'rms_over_knee',
                                   'peak_over_max', 'louder_than_off', 'macs_per_sample',
                                   'realtime_factor')}
        if g.get('decoupling_db'):
            entry['decoupling_db'] = g['decoupling_db']
        if g['level'] == 1.0:
            case['eta2'].setdefault(_key(g['eta2']), {})[g['method']] = entry
        if g['eta2'] == LEVEL_ETA2:
            case['level'].setdefault(f'{g["level"]:g}', {})[g['method']] = entry
    for case in summary['cases'].values():
        claims = {}
        for e2 in CLAIM_ETA2:
            row = case['eta2'].get(_key(e2), {})
            if not all(m in row for m in ('c_fxlms', 'oracle_inverse', 'decnet_lms')):
                continue
            c, o, dn = (row[m]['nr_db'] for m in ('c_fxlms', 'oracle_inverse', 'decnet_lms'))
            base = {m: row[m]['nr_db'] for m in BASELINES if m in row}
            best = max(base, key=base.get) if base else None
            claims[_key(e2)] = {
                'gap_db': round(o - c, 2),
                'decnet_recovers': None if o - c <= 0.05 else round((dn - c) / (o - c), 3),
                'decnet_minus_c_fxlms_db': round(dn - c, 2),
                'best_baseline': best,
                'decnet_minus_best_baseline_db': None if best is None else
                round(dn - base[best], 2),
                'holds': bool(o - c > 0.05 and (dn - c) >= 0.75 * (o - c)
                              and (best is None or dn >= base[best])),
                'decnet_decoupling_db': row['decnet_lms'].get('decoupling_db')}
            for var in ('decnet_lms:through', 'decnet_lms:linear'):
                if var in row and o - c > 0.05:
                    claims[_key(e2)][var + '_recovers'] = round(
                        (row[var]['nr_db'] - c) / (o - c), 3)
                    claims[_key(e2)][var + '_decoupling_db'] = row[var].get('decoupling_db')
        case['claim'] = claims
        case['louder_than_off'] = sorted({f'{m} at eta^2 {e2}' for e2, row in
                                          case['eta2'].items() for m, v in row.items()
                                          if v['louder_than_off'] and m != 'off'})
        case['baselines_converge_eta2_ge_2'] = {
            m: all(row[m]['nr_db'] > 3.0 for e2, row in case['eta2'].items()
                   if m in row and (e2 == 'inf' or float(e2) >= 2))
            for m in BASELINES if any(m in row for row in case['eta2'].values())}
    return summary


def table_md(summary: dict) -> str:
    lines = [f'Saturating loudspeakers (SEF): {summary["seconds"]:g}-s sessions, frame '
             f'{summary["frame"]}, seed {summary["seed"]}, every controller at its defaults '
             f'with the curve known. NR in dB over the last 10 % (power mean over the mics); '
             f'"drive/knee": c_fxlms\'s RMS(u) / (eta c). The Wiener line is the linear '
             f'plant\'s bound.', '']
    for key, case in summary['cases'].items():
        e2s = list(case['eta2'])
        methods = list(dict.fromkeys(m for row in case['eta2'].values() for m in row))
        u_ref = case['u_ref']
        lines += [f'**{key}** (u_ref {u_ref:.4g}; Wiener on the linear plant '
                  f'{case["wiener_linear_nr_db"]:.1f} dB)' if u_ref else f'**{key}**', '',
                  '| controller | ' + ' | '.join(f'eta^2 {e}' for e in e2s) + ' |',
                  '|---|' + '---|' * len(e2s)]
        for m in methods:
            cells = []
            for e in e2s:
                v = case['eta2'][e].get(m)
                cells.append('-' if v is None else f'{v["nr_db"]:.1f}'
                             + ('!' if v['louder_than_off'] else ''))
            lines.append(f'| {m} | ' + ' | '.join(cells) + ' |')
        knee = [case['eta2'][e].get('c_fxlms', {}).get('rms_over_knee') for e in e2s]
        lines.append('| drive/knee (c_fxlms) | ' + ' | '.join(
            '-' if k is None or not np.isfinite(k) or k == 0 else f'{k:.2f}'
            for k in knee) + ' |')
        if case['level']:
            lvs = list(case['level'])
            lines += ['', f'Level sweep at eta^2 = {summary["level_eta2"]:g} (drive at N x '
                          f'u_ref):', '',
                      '| controller | ' + ' | '.join(f'{lv}x' for lv in lvs) + ' |',
                      '|---|' + '---|' * len(lvs)]
            for m in methods:
                cells = [('-' if case['level'][lv].get(m) is None else
                          f'{case["level"][lv][m]["nr_db"]:.1f}') for lv in lvs]
                lines.append(f'| {m} | ' + ' | '.join(cells) + ' |')
        for e, c in case.get('claim', {}).items():
            rec = '-' if c['decnet_recovers'] is None else f'{100 * c["decnet_recovers"]:.0f} %'
            best = c['best_baseline']
            lines.append(f'\nAt eta^2 {e}: the gap c_fxlms -> oracle_inverse is '
                         f'{c["gap_db"]:.2f} dB; decnet_lms recovers {rec} of it '
                         f'({c["decnet_minus_c_fxlms_db"]:+.2f} dB against c_fxlms)'
                         + ('' if best is None else
                            f', {c["decnet_minus_best_baseline_db"]:+.2f} dB against the best '
                            f'nonlinear baseline ({best})')
                         + f'. Claim holds: **{"yes" if c["holds"] else "no"}**.'
                         + ''.join(f' {v}: {100 * c[v + "_recovers"]:.0f} %.'
                                   for v in ('decnet_lms:through', 'decnet_lms:linear')
                                   if c.get(v + '_recovers') is not None))
            for v in ('decnet_lms', 'decnet_lms:through', 'decnet_lms:linear'):
                dec = c.get('decnet_decoupling_db' if v == 'decnet_lms' else
                            v + '_decoupling_db')
                if dec:
                    lines.append(f'  {v} decoupler at the session\'s level: joint residual '
                                 f'{np.mean(dec["joint_residual_db"]):.1f} dB, direct '
                                 f'{np.mean(dec["direct_residual_db"]):.1f} dB, crosstalk '
                                 f'{np.mean(dec["crosstalk_db"]):.1f} dB.')
        if case['louder_than_off']:
            lines.append('\nLouder than no control (!): ' + ', '.join(case['louder_than_off']))
        lines.append('')
    for err in summary['errors']:
        lines.append(f'- {err["set"]}/{err["noise"]} {err["method"]} eta^2 {err["eta2"]} '
                     f'level {err["level"]}: {err["error"]}')
    return '\n'.join(lines)


def plot(summary: dict, got: list[dict], out: pathlib.Path):
    from ..plotting import pyplot
    plt = pyplot()
    cases = list(summary['cases'])
    for what, xlabel, fname in (('eta2', 'eta^2 (SEF)', 'nonlinear_eta2.png'),
                                ('level', f'drive level / u_ref (eta^2 = '
                                          f'{summary["level_eta2"]:g})', 'nonlinear_level.png')):
        fig, ax = plt.subplots(1, len(cases), figsize=(4.6 * len(cases), 4), squeeze=False)
        for c, key in enumerate(cases):
            case = summary['cases'][key]
            xs = list(case[what])
            if not xs:
                continue
            xv = [100.0 if x == 'inf' else float(x) for x in xs]
            methods = list(dict.fromkeys(m for row in case[what].values() for m in row))
            for m in methods:
                pts = [(xv[i], case[what][x][m]['nr_db']) for i, x in enumerate(xs)
                       if m in case[what][x]]
                if pts:
                    p = sorted(pts)
                    ax[0, c].plot([q[0] for q in p], [q[1] for q in p], marker='o', ms=3, lw=1,
                                  label=m, color=COLORS.get(m),
                                  ls='--' if m in ('oracle_inverse', 'decnet_lms:linear')
                                  else '-')
            if case['wiener_linear_nr_db'] is not None:
                ax[0, c].axhline(case['wiener_linear_nr_db'], color='k', lw=0.8, ls=':',
                                 label='Wiener, linear plant')
            ax[0, c].set_xscale('log')
            ax[0, c].set_xlabel(xlabel + (' (100 = linear)' if what == 'eta2' else ''))
            ax[0, c].set_ylabel('NR, last 10 % (dB)')
            ax[0, c].set_title(key)
            ax[0, c].grid(alpha=0.3)
        ax[0, 0].legend(fontsize=6)
        fig.tight_layout()
        fig.savefig(out / fname, dpi=110)
        plt.close(fig)
    # EMSE curves at the claim's eta^2
    fig, ax = plt.subplots(1, len(cases), figsize=(4.6 * len(cases), 4), squeeze=False)
    for c, key in enumerate(cases):
        for g in got:
            if (f'{g["set"]}/{g["noise"]}' == key and not g.get('error') and g['level'] == 1.0
                    and (g['eta2'] == CLAIM_ETA2[1] or g['method'] == 'wiener')
                    and g['method'] != 'off'):
                ax[0, c].plot(g['curve_t'], g['curve_db'], lw=0.8, label=g['method'],
                              color=COLORS.get(g['method']),
                              ls=':' if g['method'] == 'wiener' else '-')
        ax[0, c].set_title(f'{key}, eta^2 = {CLAIM_ETA2[1]:g}')
        ax[0, c].set_xlabel('time (s)')
        ax[0, c].set_ylabel('EMSE (dB)')
        ax[0, c].grid(alpha=0.3)
    ax[0, 0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / 'nonlinear_emse.png', dpi=110)
    plt.close(fig)


# -- the literature's single-channel trend -------------------------------------------------
LIT_ETA2 = (math.inf, 10.0, 1.0, 0.5, 0.1)
LIT_LEVELS = (0.05, 0.1, 0.15, 0.25, 0.5, 1.0)


def one_channel(set_name: str = 'room') -> paths.PathSet:
    """Channel 1 of a set alone: its primary path and its direct secondary path (K = 1)."""
    ps = pathsets.resolve(set_name)
    return dataclasses.replace(ps, primary=ps.primary[:1], secondary=ps.secondary[:1, :1],
                               meta={**ps.meta, 'name': f'{ps.name}[1]', 'channel': 1})


def literature(out, seconds: float = 30.0, seed: int = 0, noises=NOISES,
               levels=LIT_LEVELS, eta2s=LIT_ETA2, progress: bool = True) -> dict:
    """FxLMS (c_fxlms at K = 1) and THF-FxLMS over eta^2 and drive level on one channel:
    NMSE = -NR (dB, last 10 %); per level the loss of each from linear to eta^2 = 0.1."""
    from ..progress import progress_bar

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ps = one_channel()
    u_ref = loudspeaker.reference_drive(ps)
    algs = [a for a in ('c_fxlms', 'thf_fxlms', 'oracle_inverse') if a in controllers.REGISTRY]
    rows = []
    jobs = [(nz, lv, e2, a) for nz in noises for lv in levels for e2 in eta2s for a in algs
            if not (a == 'oracle_inverse' and math.isinf(e2))]
    sigs = {nz: plant.make_signals(ps, nz, int(seconds * ps.fs), seed) for nz in noises}
    for nz, lv, e2, a in progress_bar(jobs, desc='nonlinear: K = 1', disable=not progress):
        spec = '' if math.isinf(e2) else loudspeaker.parse(f'sef:{e2!r}').resolved(
            u_ref / lv).absolute_spec()
        with np.errstate(all='ignore'):
            res = engine.run(ps, a, sigs[nz], ControllerConfig(), frame_size=1,
                             loudspeaker=spec)
        nmse = -float(metrics.nr_db(res.d, res.e, TAIL)[0])
        rows.append({'noise': nz, 'level': lv, 'eta2': _key(e2), 'algorithm': a,
                     'nmse_db': round(nmse, 2), **res.loudspeaker.drive_ratio(res.u)})
    by = {(r['noise'], r['level'], r['eta2'], r['algorithm']): r['nmse_db'] for r in rows}
    trend = []
    for nz in noises:
        for lv in levels:
            t = {'noise': nz, 'level': lv}
            for a in algs:  # from linear c_fxlms (the oracle's linear limit) to eta^2 0.1
                lin = by[nz, lv, 'inf', 'c_fxlms' if a == 'oracle_inverse' else a]
                t[f'{a}_loss_db'] = round(by[nz, lv, '0.1', a] - lin, 2)
            if 'thf_fxlms' in algs:
                t['thf_minus_linear_fxlms_db'] = round(by[nz, lv, '0.1', 'thf_fxlms']
                                                       - by[nz, lv, 'inf', 'c_fxlms'], 2)
                t['holds'] = bool(2.2 <= t['c_fxlms_loss_db'] <= 4.2
                                  and abs(t['thf_minus_linear_fxlms_db']) <= 0.3)
            trend.append(t)
    summary = {'paths': ps.name, 'u_ref': u_ref, 'seconds': seconds, 'rows': rows,
               'trend': trend}
    write_json(out / 'literature_summary.json', summary)
    lines = ['| noise | drive level / u_ref | FxLMS: NMSE loss, linear -> eta^2 0.1 (dB) | '
             'THF-FxLMS at eta^2 0.1 minus linear FxLMS (dB) | oracle inverse at eta^2 0.1 '
             'minus linear FxLMS (dB) | trend holds |',
             '|---|---|---|---|---|---|']
    for t in trend:
        lines.append(f'| {t["noise"]} | {t["level"]:g} | {t["c_fxlms_loss_db"]:+.2f} | '
                     + (f'{t["thf_minus_linear_fxlms_db"]:+.2f} | ' if 'holds' in t else '- | ')
                     + (f'{t["oracle_inverse_loss_db"]:+.2f} | ' if 'oracle_inverse_loss_db'
                        in t else '- | ')
                     + (f'{"yes" if t["holds"] else "no"} |' if 'holds' in t else '- |'))
    (out / 'literature_table.md').write_text('\n'.join(lines) + '\n')
    return summary
