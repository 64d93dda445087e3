"""Fig. 6: EMSE against time for car noise with a time-varying primary path.

One run as in the paper: car-like reference noise, a path set (the built-in ``room`` by
default) whose primary paths switch to those of another set (``room-moved`` for ``room``,
``room-far-moved`` for ``room-far``; given with ``switch_to`` for any other set; the
secondary paths must be the same) at 35 s of a 70-s session (``--quick``: 10 s, switch at
3.5 s, 35 % of the run, and a Deep MANC trained for a few seconds only).
Every method runs on the same open-loop signals in the offline engine, frame size 1,
L = 160. Step sizes: each controller's default normalized step, which is the step Fig. 5's
tuning rule picked on white noise on ``room`` for c_fxlms, inverse_fxlms and decnet_lms;
for dc_fxlms Fig. 5 picked twice its default, which diverges within seconds on car noise
(its tones spread the eigenvalues of the filtered-reference correlation), so its default
(the next step of the same grid) is used. ``fig5_summary`` takes the steps of a
``fig5_summary.json`` instead. Deep MANC is trained offline on car noise for the set and
does not adapt. dc_fxlms and c_fxlms are the paper's FxLMS here, on the reference as it
is (``whiten`` 0): their default whitening of a colored reference (see
:mod:`anc_core.controllers.fxlms`) ends 0.4-0.6 dB above the bound on ``room`` (plain:
0.8-1.1) but tracks the change more slowly (back within 3 dB of its end in 2.3-5.3 s,
plain 2.0-2.1 s). The ``wiener`` bound is recomputed for each path: the optimal 160-tap
controller for the set before the switch and for the switched-to set after it (each from
the session's reference autocorrelation).
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from .. import controllers, engine, metrics, pathsets, plant
from ..controllers import ControllerConfig
from ..controllers.decoupled import PAPER_FORM
from ..jsonio import write_curves, write_json
from ..progress import progress_bar

METHODS = ['dc_fxlms', 'c_fxlms', 'inverse_fxlms', 'deep_manc', 'decnet_lms']
NOISE = 'car'
L = 160
STEP_S = metrics.CHANGE_STEP_S  # EMSE window
SMOOTH = metrics.CHANGE_SMOOTH  # windows of moving average for the plot and the recovery


SWITCH_TO = {'room': 'room-moved', 'room-far': 'room-far-moved'}


def switch_target(paths_name: str, switch_to: str | None = None) -> str:
    """The path set that the primary paths switch to: given, or the built-in pair."""
    if switch_to:
        return switch_to
    if str(paths_name) in SWITCH_TO:
        return SWITCH_TO[str(paths_name)]
    raise ValueError(f'fig6 on path set {str(paths_name)!r}: say which set its primary '
                     f'paths switch to (--switch-to PATHS); built-in pairs: '
                     + ', '.join(f'{a} -> {b}' for a, b in SWITCH_TO.items()))


# decnet_lms in its default form (the decoupler of highest structure bound, updated through
# G; docs/models.md) at its own default step, beside the paper's methods
DEFAULT_FORM = 'decnet_lms:default'


def step_sizes(fig5_summary: str | pathlib.Path | None = None) -> dict[str, float]:
    """The (normalized) step of every adaptive method: its default, or the one in
    ``fig5_summary``."""
    mu = {a: c.default_mu for a, c in controllers.REGISTRY.items() if c.default_mu > 0}
    if fig5_summary is not None:
        s = json.loads(pathlib.Path(fig5_summary).read_text())
        mu.update({a: m['mu'] for a, m in s['methods'].items() if m.get('mu')})
    return mu


def session(seconds: float, switch_s: float, seed: int = 0, eta_db: float = -40.0,
            paths_before: str = 'room', paths_after: str = 'room-moved'):
    """(path set before, path set after, switch sample, open-loop signals)."""
    ps = pathsets.resolve(paths_before)
    moved, n0 = plant.parse_scenario(f'switch:{paths_after}@{switch_s}', ps.fs)
    n = int(round(seconds * ps.fs))
    sig = plant.make_signals(ps, NOISE, n, seed, eta_db, switch=(moved, n0))
    return ps, moved, n0, sig


def run(out, quick: bool = False, seconds: float | None = None, switch_s: float | None = None,
        seed: int = 0, methods: list[str] | None = None, model_dir: str | None = None,
        fig5_summary: str | None = None, progress: bool = True, paths_name: str = 'room',
        switch_to: str | None = None) -> dict:
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seconds = seconds or (10.0 if quick else 70.0)
    switch_s = switch_s if switch_s is not None else (0.35 * seconds if quick else 35.0)
    if not 0 < switch_s < seconds:
        raise ValueError(f'the switch ({switch_s} s) must fall inside the run ({seconds} s)')
    tail_s = min(5.0, 0.2 * switch_s, 0.2 * (seconds - switch_s))
    ps, moved, n0, sig = session(seconds, switch_s, seed, paths_before=paths_name,
                                 paths_after=switch_target(paths_name, switch_to))
    mus = step_sizes(fig5_summary)
    if quick and model_dir is None and 'deep_manc' in (methods or METHODS):
        from ..deep_manc import train  # a smoke run: a few seconds of training
        model_dir = str(train.ensure(ps, tc=train.QUICK, progress=progress))
    algs = [a for a in (methods or METHODS) if a in controllers.REGISTRY]
    if 'decnet_lms' in algs and methods is None:
        algs.append(DEFAULT_FORM)  # beside the paper's form: decnet_lms at its defaults
    curves, info = {}, {}
    for alg in progress_bar(['off'] + algs, desc='fig6: methods', disable=not progress):
        if alg == DEFAULT_FORM:
            name, mu, cfg = 'decnet_lms', None, ControllerConfig(L=L)
        else:
            name = alg
            mu = mus.get(alg) if controllers.REGISTRY[alg].default_mu > 0 else None
            cfg = ControllerConfig(L=L, mu=mu, normalized=True, whiten=0, **PAPER_FORM,
                                   model_dir=model_dir if alg == 'deep_manc' else None)
        with np.errstate(all='ignore'):
            res = engine.run(ps, name, sig, cfg)
        t, curves[alg] = metrics.emse_linear(res.e, res.eta, ps.fs, STEP_S)
        info[alg] = {'mu': res.mu if mu is not None or alg == DEFAULT_FORM else None,
                     'macs_per_sample': res.macs_per_sample,
                     'diverged': bool(not np.all(np.isfinite(res.e)))}
    # The bound, recomputed for each path: room's optimum before the change, room-moved's
    # after it (a fixed controller: its EMSE after the change is moved's optimum).
    w_before = engine.run(ps, 'wiener', sig, ControllerConfig(L=L))
    w_after = engine.run(moved, 'wiener', sig, ControllerConfig(L=L))
    _, v1 = metrics.emse_linear(w_before.e, w_before.eta, ps.fs, STEP_S)
    _, v2 = metrics.emse_linear(w_after.e, w_after.eta, ps.fs, STEP_S)
    curves['wiener'] = np.where(t < switch_s, v1, v2)
    info['wiener'] = {'mu': None, 'macs_per_sample': w_before.macs_per_sample,
                      'diverged': False}

    summary = {'paths_before': ps.name, 'paths_after': moved.name, 'noise': NOISE,
               'seconds': seconds, 'switch_s': switch_s, 'switch_sample': n0,
               'seed': seed, 'L': L, 'frame_size': 1, 'eta_db': -40.0,
               'emse_step_s': STEP_S, 'steady_window_s': tail_s,
               'step_sizes': (f'from {fig5_summary}' if fig5_summary else
                              'each controller\'s default (see the module docstring)'),
               'step': 'normalized', 'fxlms_whiten': 0, 'paths_sha256': ps.digest(),
               'methods': {}}
    for alg, v in curves.items():
        summary['methods'][alg] = {**info[alg],
                                   **metrics.change_summary(t, v, switch_s, seconds, tail_s)}
    wb = summary['methods']['wiener']
    for m in summary['methods'].values():
        m['above_wiener_before_db'] = round(m['emse_before_db'] - wb['emse_before_db'], 2)
        m['above_wiener_after_db'] = round(m['emse_after_db'] - wb['emse_after_db'], 2)
    if 'deep_manc' in algs:
        summary['deep_manc_model'] = _model_info(ps, model_dir)
    write_curves(out / 'fig6.csv', t, curves)
    write_json(out / 'fig6_summary.json', summary)
    _plot(t, curves, summary, out / 'fig6.png')
    return summary


def _model_info(ps, model_dir) -> dict:
    from .. import checkpoint
    from ..deep_manc import train

    d = model_dir or train.ensure(ps, progress=False)
    _, meta = checkpoint.load_raw(d, name='deep_manc')
    keys = ('noise', 'train_seconds', 'epochs_run', 'best_val_db', 'val_nr_db', 'parameters',
            'macs_per_sample', 'latency_samples', 'receptive_field')
    return {'dir': str(d), **{k: meta.get(k) for k in keys}}


def _plot(t, curves, summary, png):
    from ..plotting import pyplot
    plt = pyplot()

    k = np.ones(SMOOTH) / SMOOTH
    fig, ax = plt.subplots(figsize=(9, 5))
    for alg, v in curves.items():
        m = summary['methods'][alg]
        sm = metrics.db(np.convolve(v, k, mode='same'))
        if alg == 'wiener':
            ax.plot(t, sm, color='k', ls='--', lw=1.0, label='Wiener bound (per path)')
        elif alg == 'off':
            ax.plot(t, sm, color='0.7', lw=1.0, label='off (no control)')
        else:
            label = alg + (' (its default form, default step)' if alg == DEFAULT_FORM else
                           f' (mu = {m["mu"]:.3g})' if m['mu'] else ' (fixed, mu = 0)')
            ax.plot(t, sm, lw=1.2, label=label)
    ax.axvline(summary['switch_s'], color='r', lw=0.8, ls=':')
    ax.text(summary['switch_s'], ax.get_ylim()[1], ' primary path changes', color='r',
            va='top', fontsize=8)
    ax.set_xlabel('time (s)')
    ax.set_ylabel('EMSE (dB)')
    ax.set_title(f'Fig. 6: EMSE, car noise, one run, {summary["paths_before"]} -> '
                 f'{summary["paths_after"]} at {summary["switch_s"]:g} s, L = {summary["L"]} '
                 f'(0.25-s moving average)', fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)
