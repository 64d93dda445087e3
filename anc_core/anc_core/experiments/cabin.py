"""``anc experiment cabin``: every controller in the four-seat car cabin at K = 4 and 8.

For each set (``cabin4``, ``cabin8``) and noise (white, car), every controller runs at its
defaults (L = 160, its default step, frame 32 as in the graph) on the same signals
(240 s, background noise -40 dB; ``--quick`` 10 s: at K = 8 the FxLMS controllers'
default steps take 1-2 minutes to come within 3 dB of the bound, so the last 10 % of a
60-s run is not their steady state). Per microphone and per seat: the NR over the last
10 %, the steady EMSE (mean of (e - eta)^2 over the last 10 %) and its
distance to the Wiener bound's (the optimal causal FIR controller of the same length on
the same signals), and the convergence time (the EMSE within 3 dB of its own steady
state); per controller its multiply-adds per sample and its speed in that run.

The moved part (``cabin8`` by default): the adaptive controllers run as long again after
the primary paths change to ``cabin8-moved`` (the listeners' heads moved) at the session's
length; per controller the time after the change until its EMSE is back within 3 dB of its
post-change steady state (:func:`anc_core.metrics.change_summary`).

The paper's claim is judged per set and noise: decoupling (decnet_lms) beats
decentralized control (dc_fxlms) under crosstalk, i.e. its mean steady EMSE is lower.
Networks are trained (and cached) before the runs: DecNet on each set's own secondary
paths, Deep MANC on car noise (its default).
"""

from __future__ import annotations

import pathlib
import time

import numpy as np

from .. import controllers, engine, metrics, pathsets, plant
from ..controllers import ControllerConfig
from ..jsonio import write_json

SETS = ('cabin4', 'cabin8')
MOVED = {'cabin8': 'cabin8-moved', 'cabin4': 'cabin4-moved'}  # the set after the change
MOVED_SETS = ('cabin8',)
MOVED_METHODS = ('dc_fxlms', 'c_fxlms', 'decnet_lms', 'decnet_lms:crosstalk',
                 'decnet_lms:allpass')
NOISES = ('white', 'car')
METHODS = ('dc_fxlms', 'c_fxlms', 'inverse_fxlms', 'decnet_lms', 'decnet_lms:crosstalk',
           'decnet_lms:allpass', 'decnet_lms:paper', 'deep_manc')


def _method(method: str) -> tuple[str, ControllerConfig]:
    """(registered algorithm, its config): ``:paper`` the paper's decoupled form (a
    decoupler to a delay, Eq. (18)); ``:crosstalk`` / ``:allpass`` that decoupler target
    (the highest structure bound / the flattest decoupled plant); else the defaults."""
    from ..controllers.decoupled import PAPER_FORM

    alg, _, how = method.partition(':')
    if how == 'paper':
        return alg, ControllerConfig(**PAPER_FORM)
    if how in ('crosstalk', 'allpass'):
        return alg, ControllerConfig(decnet_target=how)
    return alg, ControllerConfig()
FRAME = 32
TAIL = 0.1
COLORS = {'wiener': 'k', 'dc_fxlms': 'tab:blue', 'c_fxlms': 'tab:orange',
          'decnet_lms:paper': 'salmon', 'decnet_lms:allpass': 'tab:brown',
          'decnet_lms:crosstalk': 'tab:pink',
          'inverse_fxlms': 'tab:green', 'decnet_lms': 'tab:red',
          'deep_manc': 'tab:purple'}


def _seat_mean_db(values_db, seats) -> dict[str, float]:
    """Per seat: the power mean (in dB) of its microphones' values."""
    out = {}
    for s in dict.fromkeys(seats):
        v = [values_db[k] for k in range(len(seats)) if seats[k] == s]
        out[s] = round(float(metrics.db(np.mean(10 ** (np.asarray(v) / 10)))), 2)
    return out


def _steady_emse(res) -> np.ndarray:
    n = res.e.shape[1]
    a = int(round(n * (1 - TAIL)))
    return np.mean((res.e[:, a:] - res.eta[:, a:]) ** 2, axis=1)


def cell(set_name: str, noise: str, method: str, seconds: float, seed: int) -> dict:
    """One controller on one set and noise: its figures and its EMSE curve (and for a
    decoupled one, its structure bound on the session's reference)."""
    ps = pathsets.resolve(set_name)
    sig = plant.make_signals(ps, noise, int(seconds * ps.fs), seed)
    alg, cfg = _method(method)
    t0 = time.perf_counter()
    with np.errstate(all='ignore'):
        res = engine.run(ps, alg, sig, cfg, frame_size=FRAME)
    wall = time.perf_counter() - t0
    form = None
    if alg in ('decnet_lms', 'inverse_fxlms'):
        from .. import structure
        ctrl = engine.make_controller(alg, ps, cfg, sig.x)
        form = {'target': ctrl.target, 'tau': ctrl.tau, 'update': ctrl.update,
                **structure.bounds(ps, ctrl.decoupler, sig.x, cfg.L)}
    t, v = metrics.emse_linear(res.e, res.eta, ps.fs)
    finite = bool(np.all(np.isfinite(res.e)))
    conv = metrics.convergence_time(t, v) if finite else float('nan')
    return {'set': set_name, 'noise': noise, 'algorithm': method, 'form': form,
            'nr_db': np.round(metrics.nr_db(res.d, res.e, TAIL), 2).tolist(),
            'emse_steady': _steady_emse(res).tolist(), 'finite': finite,
            'convergence_s': None if not np.isfinite(conv) else round(float(conv), 2),
            'macs_per_sample': int(res.macs_per_sample),
            'realtime_factor': round(float(res.realtime_factor), 1),
            'wall_s': round(wall, 1), 'curve_t': t[::10].tolist(),
            'curve_db': np.round(metrics.db(v[::10]), 2).tolist()}


def moved_cell(set_name: str, noise: str, method: str, seconds: float, seed: int) -> dict:
    """One controller through a primary-path change: ``seconds`` on ``set_name``, then as
    long on its moved twin (same secondary paths); the recovery after the change."""
    ps = pathsets.resolve(set_name)
    n0 = int(seconds * ps.fs)
    sig = plant.make_signals(ps, noise, 2 * n0, seed, switch=(pathsets.resolve(MOVED[set_name]),
                                                               n0))
    alg, cfg = _method(method)
    with np.errstate(all='ignore'):
        res = engine.run(ps, alg, sig, cfg, frame_size=FRAME)
    t, v = metrics.emse_linear(res.e, res.eta, ps.fs)
    finite = bool(np.all(np.isfinite(res.e)))
    ch = metrics.change_summary(t, v, seconds, 2 * seconds, TAIL * seconds) if finite else {}
    rec = ch.get('recovery_to_3db_s')
    return {'set': set_name, 'noise': noise, 'algorithm': method, 'moved': True,
            'finite': finite, 'nr_after_db': np.round(metrics.nr_db(res.d, res.e, TAIL * 0.5),
                                                       2).tolist(),
            'recovery_s': None if rec is None or not np.isfinite(rec) else rec,
            **{k: v for k, v in ch.items() if k != 'recovery_to_3db_s'}}


def run(out, quick: bool = False, seconds: float | None = None, seed: int = 0,
        sets=SETS, noises=NOISES, methods=METHODS, workers: int | None = None,
        progress: bool = True, moved_sets=MOVED_SETS) -> dict:
    from ..sweep import parallel_map

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seconds = float(seconds or (10.0 if quick else 240.0))
    methods = [m for m in methods if m.partition(':')[0] in controllers.REGISTRY]
    # The networks first, here (cached): the runs then only load them.
    for name in sets:
        ps = pathsets.resolve(name)
        for m in methods:
            alg, cfg = _method(m)
            controllers.REGISTRY[alg].prepare(cfg, ps)
    cells = [(s, nz, a, seconds, seed) for s in sets for nz in noises
             for a in ('off', 'wiener', *methods)]
    got = parallel_map(cell, cells, workers, progress, 'cabin: sessions')
    moved = [(s, nz, a, seconds, seed) for s in moved_sets if s in sets for nz in noises
             for a in MOVED_METHODS if a in methods]
    moves = parallel_map(moved_cell, moved, workers, progress, 'cabin: moved heads') \
        if moved else []
    summary = summarize(got, seconds, seed)
    summary['moved'] = summarize_moved(moves, seconds)
    write_json(out / 'cabin_summary.json', summary)
    (out / 'cabin_table.md').write_text(table_md(summary))
    plot(summary, got, out / 'cabin.png')
    return summary


def summarize(got: list[dict], seconds: float, seed: int) -> dict:
    by = {(g['set'], g['noise'], g['algorithm']): g for g in got}
    summary = {'seconds': seconds, 'seed': seed, 'frame': FRAME, 'cases': {}}
    for (s, nz) in dict.fromkeys((g['set'], g['noise']) for g in got):
        seats = pathsets.resolve(s).meta['seats']
        w = np.asarray(by[s, nz, 'wiener']['emse_steady'])
        case = {'seats': list(dict.fromkeys(seats)), 'methods': {}}
        for (s2, nz2, alg), g in by.items():
            if (s2, nz2) != (s, nz):
                continue
            emse = np.asarray(g['emse_steady'])
            gap = metrics.db(emse) - metrics.db(w)
            f = g.get('form')
            # the structure bound's steady EMSE is the Wiener run's raised by the bounds'
            # distance on this reference (both without the background noise)
            above_structure = None if not f else _seat_mean_db(
                gap - (np.asarray(f['wiener_db']) - np.asarray(f['structure_db'])), seats)
            # Diverged: not finite, or louder than without control at some mic at the end.
            diverged = not g['finite'] or min(g['nr_db']) < 0
            case['methods'][alg] = {
                'nr_db': g['nr_db'], 'nr_seat_db': _seat_mean_db(g['nr_db'], seats),
                'emse_steady_db': round(float(metrics.db(np.mean(emse))), 2),
                'above_wiener_db': np.round(gap, 2).tolist(),
                'above_wiener_seat_db': _seat_mean_db(gap, seats),
                'above_structure_seat_db': above_structure,
                'diverged': diverged,
                'convergence_s': None if diverged else g['convergence_s'],
                'macs_per_sample': g['macs_per_sample'],
                'realtime_factor': g['realtime_factor'], 'form': g.get('form')}
        adaptive = [a for a in case['methods'] if a not in ('off', 'wiener', 'deep_manc')]
        best = min(adaptive, key=lambda a: case['methods'][a]['emse_steady_db'])
        worst_gap = max(case['methods'][best]['above_wiener_seat_db'].values())
        m = case['methods']
        claim = None
        if 'decnet_lms' in m and 'dc_fxlms' in m:
            diff = m['dc_fxlms']['emse_steady_db'] - m['decnet_lms']['emse_steady_db']
            claim = {'decnet_minus_dc_emse_db': round(-diff, 2),
                     'holds': bool(diff > 0 and not m['decnet_lms']['diverged'])}
        case.update({'best_adaptive': best, 'best_worst_seat_above_wiener_db': worst_gap,
                     'best_within_3db_of_wiener_every_seat': bool(worst_gap <= 3.0),
                     'claim_decoupling_beats_decentralized': claim})
        summary['cases'][f'{s}/{nz}'] = case
    return summary


def summarize_moved(moves: list[dict], seconds: float) -> dict:
    """Per set and noise: each controller's recovery after the change, and its ratio to
    c_fxlms's."""
    out: dict = {}
    for g in moves:
        case = out.setdefault(f'{g["set"]}/{g["noise"]}', {'switch_s': seconds,
                                                          'to': MOVED[g['set']],
                                                          'methods': {}})
        diverged = not g['finite'] or min(g['nr_after_db']) < 0
        case['methods'][g['algorithm']] = {
            'recovery_s': None if diverged else g['recovery_s'], 'diverged': diverged,
            'nr_after_db': g['nr_after_db'], 'emse_before_db': g.get('emse_before_db'),
            'emse_after_db': g.get('emse_after_db')}
    for case in out.values():
        ref = case['methods'].get('c_fxlms', {}).get('recovery_s')
        for m in case['methods'].values():
            r = m['recovery_s']
            m['vs_c_fxlms'] = round(r / ref, 2) if r is not None and ref else None
    return out


def table_md(summary: dict) -> str:
    lines = [f'Cabin sessions: {summary["seconds"]:g} s, frame {summary["frame"]}, seed '
             f'{summary["seed"]}, every controller at its defaults. NR: last 10 %, power '
             f'mean of each seat\'s mics; "vs Wiener": steady EMSE above the Wiener '
             f'bound\'s, worst seat; "vs its structure bound": above the bound of the '
             f'decoupled structure in use (docs/models.md).', '']
    for key, case in summary['cases'].items():
        seats = case['seats']
        lines += [f'**{key}**', '',
                  '| controller | ' + ' | '.join(f'NR {s} (dB)' for s in seats)
                  + ' | vs Wiener, worst seat (dB) | vs its structure bound, worst seat (dB) '
                    '| converges in (s) | MAC/sample | x real time |',
                  '|---|' + '---|' * (len(seats) + 5)]
        for alg, m in case['methods'].items():
            nr = ' | '.join(f'{m["nr_seat_db"][s]:.1f}' for s in seats)
            gap = max(m['above_wiener_seat_db'].values())
            conv = '-' if m['convergence_s'] is None else f'{m["convergence_s"]:g}'
            st = m.get('above_structure_seat_db')
            st = '-' if not st else f'{max(st.values()):+.1f}'
            lines.append(f'| {alg}{" (diverged)" if m["diverged"] else ""} | {nr} | '
                         f'{gap:+.1f} | {st} | {conv} | {m["macs_per_sample"]} | '
                         f'{m["realtime_factor"]:g} |')
        c = case['claim_decoupling_beats_decentralized']
        verdict = '' if c is None else (
            f' Decoupling beats decentralized control: **{"yes" if c["holds"] else "no"}** '
            f'(decnet_lms steady EMSE {c["decnet_minus_dc_emse_db"]:+.1f} dB against '
            f'dc_fxlms).')
        for alg, m in case['methods'].items():
            f = m.get('form')
            if f:
                lines.append(f'- {alg}: decoupler to {f["target"]} (tau {f["tau"]}), update '
                             f'{f["update"]}: structure bound {f["structure_db_total"]:.1f} '
                             f'dB, Wiener bound {f["wiener_db_total"]:.1f} dB (L {f["L"]}, '
                             f'this reference)')
        lines += ['', f'Best adaptive: {case["best_adaptive"]}, '
                      f'{case["best_worst_seat_above_wiener_db"]:+.1f} dB above the Wiener '
                      f'bound at its worst seat.' + verdict, '']
    for key, case in summary.get('moved', {}).items():
        lines += [f'**{key}, primary paths changed to {case["to"]} at {case["switch_s"]:g} s**',
                  '', '| controller | back within 3 dB after (s) | over c_fxlms\'s | NR at the '
                      'end, worst mic (dB) |', '|---|---|---|---|']
        for alg, m in case['methods'].items():
            r = 'diverged' if m['diverged'] else ('-' if m['recovery_s'] is None
                                                  else f'{m["recovery_s"]:g}')
            ratio = '-' if m['vs_c_fxlms'] is None else f'{m["vs_c_fxlms"]:g}'
            lines.append(f'| {alg} | {r} | {ratio} | {min(m["nr_after_db"]):.1f} |')
        lines.append('')
    return '\n'.join(lines)


def plot(summary: dict, got: list[dict], png: pathlib.Path):
    from ..plotting import pyplot
    plt = pyplot()
    cases = list(summary['cases'])
    fig, ax = plt.subplots(2, len(cases), figsize=(4.6 * len(cases), 8), squeeze=False)
    for c, key in enumerate(cases):
        case = summary['cases'][key]
        seats = case['seats']
        algs = [a for a in case['methods'] if a != 'off']
        wdt = 0.8 / len(algs)
        for i, alg in enumerate(algs):
            v = [case['methods'][alg]['nr_seat_db'][s] for s in seats]
            ax[0, c].bar(np.arange(len(seats)) + (i - len(algs) / 2 + 0.5) * wdt, v, wdt,
                         label=alg, hatch='//' if alg == 'wiener' else None,
                         fill=alg != 'wiener', color=COLORS.get(alg), edgecolor='k', lw=0.5)
        ax[0, c].set_xticks(np.arange(len(seats)), [s.replace(' ', '\n') for s in seats],
                            fontsize=8)
        ax[0, c].set_ylabel('NR, last 10 % (dB)')
        ax[0, c].set_title(key)
        ax[0, c].grid(alpha=0.3, axis='y')
        for g in got:
            if f'{g["set"]}/{g["noise"]}' == key and g['algorithm'] != 'off':
                ax[1, c].plot(g['curve_t'], g['curve_db'], lw=0.9, label=g['algorithm'],
                              ls='--' if g['algorithm'] == 'wiener' else '-',
                              color=COLORS.get(g['algorithm'], 'k'))
        ax[1, c].set_xlabel('time (s)')
        ax[1, c].set_ylabel('EMSE, mean over mics (dB)')
        ax[1, c].grid(alpha=0.3)
    ax[0, 0].legend(fontsize=7)
    ax[1, 0].legend(fontsize=7)
    fig.suptitle('Four-seat car cabin: every controller at its defaults')
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png
