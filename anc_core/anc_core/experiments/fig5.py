"""Fig. 5: averaged EMSE learning curves for a white-noise reference, every method, with the
Wiener bound, L = 160, on any path set (the built-in room by default).

Step-size tuning rule (written down, applied to every adaptive method alike): on a
separate tuning seed, run the normalized step mu = mu_default * 2^k for k = -4 .. 3 (steps
of 2 or more are not normalized steps and count as unstable). A step is *stable* if
the run stays finite and its steady-state EMSE (mean of the last 10 %) is at least 10 dB
below the uncontrolled EMSE. Among the stable steps, take the largest whose steady state
is within 3 dB of the lowest steady state reached by any stable step of that method:
the fastest convergence that gives up at most 3 dB of final EMSE. The result is cached
per path set (by its SHA-256), noise, run length and L.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib

import numpy as np

from .. import controllers, engine, metrics, pathsets, plant
from ..controllers import ControllerConfig
from ..controllers.decoupled import PAPER_FORM
from ..jsonio import write_curves, write_json

METHODS = ['dc_fxlms', 'c_fxlms', 'inverse_fxlms', 'decnet_lms', 'deep_manc']
# beside the paper's methods (tuned, in the paper's form): decnet_lms at its defaults (the
# decoupler of highest structure bound, updated through G; docs/models.md), untuned
DEFAULT_FORM = 'decnet_lms:default'
TUNE_SEED = 1000
TUNING_VERSION = 3  # bumped when a controller's update changes (3: decnet_lms band rule)


def methods() -> list[str]:
    return [m for m in METHODS if m in controllers.REGISTRY]


def _emse(ps, alg, sig, cfg):
    res = engine.run(ps, alg, sig, cfg)
    t, v = metrics.emse_linear(res.e, res.eta, ps.fs)
    return t, v, res


def _tune_cell(ps, alg, mu, n, cfg_base, noise_kind):
    """One step of the tuning grid: the steady-state EMSE (dB; inf when not finite)."""
    sig = plant.make_signals(ps, noise_kind, n, TUNE_SEED)
    cfg = dataclasses.replace(cfg_base, mu=mu, normalized=True)
    with np.errstate(all='ignore'):
        _, v, _ = _emse(ps, alg, sig, cfg)
    return float(metrics.steady_state_db(v)) if np.all(np.isfinite(v)) else float('inf')


def _grid(alg) -> list[float]:
    mu0 = controllers.REGISTRY[alg].default_mu
    return [mu0 * 2.0 ** k for k in range(-4, 4)]


def _choose(alg, table, off_steady_db) -> dict:
    for r in table:
        r['stable'] = bool(np.isfinite(r['steady_db']) and r['steady_db'] < off_steady_db - 10)
    stable = [r for r in table if r['stable']]
    if not stable:
        raise RuntimeError(f'{alg}: no stable step size in the tuning grid')
    best = min(r['steady_db'] for r in stable)
    chosen = max(r['mu'] for r in stable if r['steady_db'] <= best + 3.0)
    return {'mu': chosen, 'grid': table}


def tune_mu(ps, alg, n, cfg_base: ControllerConfig, off_steady_db: float,
            noise_kind: str = 'white') -> dict:
    """The tuning rule of the module docstring for one method (normalized steps)."""
    table = [{'mu': mu, 'steady_db': float('inf') if mu >= 2.0 else
              _tune_cell(ps, alg, mu, n, cfg_base, noise_kind)} for mu in _grid(alg)]
    return _choose(alg, table, off_steady_db)


def tuned_steps(ps, algs: list[str], n: int, noise_kind: str = 'white', L: int = 160,
                progress: bool = True, workers: int | None = None) -> dict[str, dict]:
    """The tuning rule's step for every adaptive method in ``algs``, cached in the model
    cache per path set (SHA-256), noise, run length, L, default steps and leakages."""
    from ..cache import cache_dir

    base = ControllerConfig(L=L, **PAPER_FORM)
    adaptive = [a for a in algs if controllers.REGISTRY[a].default_mu > 0]
    key = json.dumps({'version': TUNING_VERSION, 'paths': ps.digest(), 'noise': noise_kind,
                      'n': n, 'L': L,
                      'seed': TUNE_SEED, 'defaults': {a: controllers.REGISTRY[a].default_mu
                                                      for a in adaptive},
                      'leakage': {a: controllers.REGISTRY[a].default_leakage
                                  for a in adaptive}}, sort_keys=True)
    f = (cache_dir() / 'tuning' /
         f'{ps.name}-{noise_kind}-{hashlib.sha256(key.encode()).hexdigest()[:16]}.json')
    cached = json.loads(f.read_text()) if f.is_file() else {}
    todo = [a for a in adaptive if a not in cached]
    if todo:
        off_sig = plant.make_signals(ps, noise_kind, n, TUNE_SEED)
        _, off_v, _ = _emse(ps, 'off', off_sig, base)
        off_db = metrics.steady_state_db(off_v)
        from ..sweep import parallel_map
        cells = [(ps, alg, mu, n, base, noise_kind) for alg in todo for mu in _grid(alg)
                 if mu < 2.0]
        steady = parallel_map(_tune_cell, cells, workers, progress,
                              f'fig5: tuning mu on {ps.name}')
        got = {(c[1], c[2]): v for c, v in zip(cells, steady, strict=True)}
        for alg in todo:
            cached[alg] = _choose(alg, [{'mu': mu, 'steady_db': got.get((alg, mu),
                                                                          float('inf'))}
                                        for mu in _grid(alg)], off_db)
        f.parent.mkdir(parents=True, exist_ok=True)
        tmp = f.with_suffix('.tmp')
        tmp.write_text(json.dumps(cached, indent=1))
        tmp.replace(f)
    elif progress:
        print(f'fig5: tuned steps for {ps.name!r} ({noise_kind}) from the cache {f}')
    if progress:
        print('fig5: normalized steps ' + ', '.join(f'{a} {cached[a]["mu"]:.3g}'
                                                     for a in adaptive))
    return {a: cached[a] for a in adaptive}


def _mc_run(ps, seed, n, algs, mus, extra_cfg):
    """One Monte Carlo run: every method on the signals of ``seed``; (t, {alg: (EMSE curve,
    MAC/sample)})."""
    sig = plant.make_signals(ps, 'white', n, seed=seed)
    got = {}
    for alg in algs:
        if alg == DEFAULT_FORM:  # decnet_lms as it runs by default, at its default step
            cfg, name = ControllerConfig(L=160), 'decnet_lms'
        else:
            cfg = ControllerConfig(L=160, mu=mus[alg], normalized=True,
                                   **{**PAPER_FORM, **extra_cfg.get(alg, {})})
            name = alg
        t, v, res = _emse(ps, name, sig, cfg)
        got[alg] = (v, res.macs_per_sample)
    return t, got


def run(out, runs: int = 20, quick: bool = False, seconds: float | None = None,
        paths_name: str = 'room', progress: bool = True, workers: int | None = None) -> dict:
    """Fig. 5; the tuning grid and the Monte Carlo runs run on ``workers`` local processes
    (default: every core) through :func:`anc_core.sweep.parallel_map`."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if quick:
        runs = min(runs, 3)
    seconds = seconds or (6.0 if quick else 60.0)
    ps = pathsets.resolve(paths_name)
    n = int(seconds * ps.fs)
    base = ControllerConfig(L=160, **PAPER_FORM)

    off_sig = plant.make_signals(ps, 'white', n, TUNE_SEED)
    _, off_v, _ = _emse(ps, 'off', off_sig, base)
    off_db = metrics.steady_state_db(off_v)
    algs = methods()
    for alg in algs:  # models trained once, here, before the workers need them
        if alg != 'deep_manc':
            controllers.REGISTRY[alg].prepare(base, ps)
    tuning = tuned_steps(ps, algs, n, 'white', 160, progress, workers)

    extra_cfg = {}
    if 'deep_manc' in algs:  # the paper trains Deep MANC on the noise type: white here
        from ..deep_manc import train as deep_manc_train
        tc = deep_manc_train.QUICK if quick else deep_manc_train.TrainConfig()
        extra_cfg['deep_manc'] = {'model_dir': str(deep_manc_train.ensure(
            ps, tc=tc, noise_kind='white', progress=progress))}
    shown = algs + ([DEFAULT_FORM] if 'decnet_lms' in algs else [])
    if DEFAULT_FORM in shown:
        controllers.REGISTRY['decnet_lms'].prepare(ControllerConfig(L=160), ps)
    curves = {a: [] for a in shown + ['wiener']}
    extra = {}
    from ..sweep import parallel_map
    mus = {a: tuning[a]['mu'] if a in tuning else None for a in shown + ['wiener']}
    runs_out = parallel_map(_mc_run, [(ps, r, n, shown + ['wiener'], mus, extra_cfg)
                                      for r in range(runs)], workers, progress,
                            'fig5: Monte Carlo runs')
    t = runs_out[0][0]
    for _, got in runs_out:
        for alg, (v, macs) in got.items():
            curves[alg].append(v)
            extra.setdefault(alg, {'macs_per_sample': macs})
    mean = {a: np.mean(np.array(v), axis=0) for a, v in curves.items()}
    summary = {'runs': runs, 'seconds': seconds, 'paths': ps.name,
               'paths_sha256': ps.digest(), 'L': 160, 'step': 'normalized',
               'tuning_rule': __doc__.split('Step-size tuning rule')[1].strip(),
               'off_emse_db': off_db, 'methods': {}}
    wiener_db = metrics.steady_state_db(mean['wiener'])
    for alg in shown + ['wiener']:
        steady = metrics.steady_state_db(mean[alg])
        summary['methods'][alg] = {
            'mu': tuning.get(alg, {}).get('mu'),
            'steady_state_emse_db': round(steady, 2),
            'above_wiener_db': round(steady - wiener_db, 2),
            'time_to_3db_s': metrics.convergence_time(t, mean[alg]),
            'macs_per_sample': extra[alg]['macs_per_sample'],
            'tuning_grid': tuning.get(alg, {}).get('grid')}
    summary['decoupling_db'] = _decoupling(ps, algs)
    summary['structure_bounds'] = _structure_bounds(ps, shown, n, wiener_db)
    write_curves(out / 'fig5.csv', t, {a: mean[a] for a in shown + ['wiener']})
    write_json(out / 'fig5_summary.json', summary)
    _plot(t, mean, summary, out / 'fig5.png')
    return summary


def _decoupling(ps, algs) -> dict:
    from ..decnet.report import decoupling_report
    rep = {}
    for alg in ('inverse_fxlms', 'decnet_lms'):
        if alg in algs:
            ctrl = controllers.make(alg, ControllerConfig(L=160, **PAPER_FORM), ps)
            rep[alg] = decoupling_report(ctrl.decoupler, ps, level=_level(ps))
    return rep


def _structure_bounds(ps, shown, n, wiener_db) -> dict:
    """Each decoupled method's structure bound (anc_core.structure) on the runs' white
    reference, as a steady EMSE level: the measured Wiener line moved by the bounds'
    predicted difference (so both share the runs' background noise)."""
    from .. import structure

    rxx = controllers.autocorr(plant.make_signals(ps, 'white', n, 0).x,
                               160 + ps.Lp + ps.Ls)
    w = structure.wiener_bound(ps, rxx, 160)
    out = {}
    for alg in shown:
        name, _, how = alg.partition(':')
        if name not in ('decnet_lms', 'inverse_fxlms'):
            continue
        cfg = ControllerConfig(L=160) if how == 'default' else ControllerConfig(
            L=160, **PAPER_FORM)
        ctrl = controllers.make(name, cfg, ps)
        G = structure.decoupled_fir(ps.secondary,
                                    structure.decoupler_fir(ctrl.decoupler, ps.K))
        b = structure.structure_bound(ps, G, rxx, 160)
        gap = float(10 * np.log10(np.sum(b.e_power) / np.sum(w.e_power)))
        out[alg] = {'target': ctrl.target, 'tau': ctrl.tau, 'update': ctrl.update,
                    'structure_nr_db': round(b.nr_db_total, 2),
                    'wiener_nr_db': round(w.nr_db_total, 2),
                    'steady_emse_db': round(wiener_db + max(gap, 0.0), 2)}
    return out


def _level(ps) -> float:
    return float(np.sqrt(np.mean(np.sum(ps.primary ** 2, axis=(1, 2)))))


def _plot(t, mean, summary, png):
    from ..plotting import pyplot
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(8, 5))
    for alg, v in mean.items():
        if alg == 'wiener':
            continue
        mu = summary['methods'][alg]['mu']
        label = ('decnet_lms, its default form (default step)' if alg == DEFAULT_FORM else
                 alg + (f' (mu = {mu:.3g})' if mu else ' (fixed)'))
        ax.plot(t, metrics.db(v), label=label, lw=1.2)
    ax.axhline(summary['methods']['wiener']['steady_state_emse_db'], color='k', ls='--',
               label='Wiener bound')
    for alg, b in summary.get('structure_bounds', {}).items():
        ax.axhline(b['steady_emse_db'], color='gray', ls=':', lw=1.0)
        ax.annotate(f'structure bound, {alg} ({b["target"]})', (t[-1], b['steady_emse_db']),
                    ha='right', va='bottom', fontsize=7, color='gray')
    ax.set_xlabel('time (s)')
    ax.set_ylabel('EMSE (dB)')
    ax.set_title(f'Fig. 5: averaged EMSE, white noise, {summary["runs"]} runs, '
                 f'L = {summary["L"]}, path set {summary["paths"]}')
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)
