"""Robust DecNet (the paper's future work, section IV): one DecNet over several secondary-path
sets, and what it buys when the secondary paths are not the ones it was trained on.

Sets: the nominal built-in set (``room`` by default) and its jitters
``pathsets.builtin(name, seed=s)`` (every position moved by up to 5 cm: head and seat
positions). The robust DecNet is trained over the nominal set and the jitters of
``TRAIN_SEEDS``; the held-out jitters (``HELD_OUT``) are seen by no DecNet but their own.

1. Held-out table: on each held-out jitter, decnet_lms (white noise, 60 s, frame 32, its
   defaults) with (a) the nominal set's DecNet, (b) the robust DecNet, (c) a DecNet trained
   on that very set; NR per mic over the last 10 % and the decoupling residual of each.
2. Secondary-path change: car noise, 70 s, the secondary paths switch at 35 s from the
   nominal set's to the first held-out jitter's (the primary paths stay); decnet_lms with
   the nominal and the robust DecNet, c_fxlms and dc_fxlms (whose secondary-path model is
   then wrong too), frame 1; EMSE before, just after and at the end, as in Fig. 6.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib

import numpy as np

from .. import engine, metrics, paths, pathsets, plant
from ..controllers import ControllerConfig
from ..jsonio import write_json
from ..progress import progress_bar

TRAIN_SEEDS = (1, 2, 3, 4)
HELD_OUT = (11, 12, 13)


def robust_model(base: paths.PathSet, also: list, tc, progress: bool,
                 tau: int | None = None) -> pathlib.Path:
    """The robust DecNet over ``base`` and ``also``, in the first-use cache (keyed by every
    set's hash and the training configuration); ``tau`` defaults to the largest causal one
    for every set."""
    from .. import checkpoint
    from ..cache import cache_dir
    from ..decnet import train

    sets = [base, *also]
    tau = min(train.default_tau(o) for o in sets) if tau is None else tau
    cfg = train.default_config(base, tau=tau)
    blob = json.dumps([[o.digest() for o in sets], dataclasses.asdict(cfg),
                       dataclasses.asdict(tc)], sort_keys=True)
    d = cache_dir() / f'decnet-robust-{base.name}-' \
        f'{hashlib.sha256(blob.encode()).hexdigest()[:16]}'

    def build(tmp):
        model, info = train.train(base, cfg, tc, progress=progress, also=tuple(also))
        train.save(model, info, base, tmp, also=tuple(also))

    return checkpoint.cached(d, 'decnet', build,
                             f'anc: training a robust DecNet over {len(sets)} sets'
                             if progress else '')



def run(out, base: str = 'room', quick: bool = False, progress: bool = True) -> dict:
    from ..decnet import checkpoint, train
    from ..decnet.report import decoupling_report

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tc = train.TrainConfig(epochs=3, steps_per_epoch=5) if quick else train.TrainConfig()
    nominal = pathsets.builtin(base)
    train_seeds = TRAIN_SEEDS[:2] if quick else TRAIN_SEEDS
    held = HELD_OUT[:1] if quick else HELD_OUT
    jit = {s: pathsets.builtin(base, seed=s) for s in (*train_seeds, *held)}
    # one tau for every DecNet: causal on every set (the jitters move the primary direct
    # sound by up to 4 samples)
    tau = min(train.default_tau(o) for o in (nominal, *jit.values()))
    models = {'nominal': train.ensure(nominal, train.default_config(nominal, tau=tau), tc,
                                      progress=progress),
              'robust': robust_model(nominal, [jit[s] for s in train_seeds], tc, progress,
                                     tau)}
    seconds = 10.0 if quick else 60.0
    rows = []
    for s in progress_bar(held, desc='robust: held-out sets', disable=not progress):
        ps = jit[s]
        exact = train.ensure(ps, train.default_config(ps, tau=tau), tc, progress=progress)
        sig = plant.make_signals(ps, 'white', int(seconds * ps.fs), 0)
        for name, d in (('nominal', models['nominal']), ('robust', models['robust']),
                        ('exact', exact)):
            cfg = ControllerConfig(model_dir=str(d), allow_model_mismatch=True)
            res = engine.run(ps, 'decnet_lms', sig, cfg, frame_size=32)
            rep = decoupling_report(checkpoint.load(d, ps, allow_mismatch=True), ps)
            rows.append({'set': f'{base} seed {s}', 'decnet': name,
                         'nr_db': [round(float(v), 2) for v in metrics.nr_db(res.d, res.e)],
                         'direct_residual_db': rep['direct_residual_db'],
                         'crosstalk_db': rep['crosstalk_db']})
    switch = _secondary_switch(out, nominal, jit[held[0]], models, quick, progress)
    summary = {'base': base, 'train_seeds': list(train_seeds), 'held_out': list(held),
               'tau': tau, 'seconds': seconds, 'held_out_table': rows,
               'secondary_switch': switch}
    write_json(out / 'robust_summary.json', summary)
    _plot_table(rows, out / 'robust_held_out.png')
    return summary


def _secondary_switch(out, nominal, moved, models, quick, progress) -> dict:
    from ..plotting import pyplot
    plt = pyplot()

    seconds, switch_s = (10.0, 5.0) if quick else (70.0, 35.0)
    n0 = int(switch_s * nominal.fs)
    sig = plant.make_signals(nominal, 'car', int(seconds * nominal.fs), 0)
    tail_s = min(5.0, 0.2 * switch_s)
    runs = {'dc_fxlms': ('dc_fxlms', None), 'c_fxlms': ('c_fxlms', None),
            'decnet_lms (nominal DecNet)': ('decnet_lms', models['nominal']),
            'decnet_lms (robust DecNet)': ('decnet_lms', models['robust'])}
    res_all = {}
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for label, (alg, d) in progress_bar(runs.items(), desc='robust: secondary switch',
                                disable=not progress):
        cfg = ControllerConfig(model_dir=None if d is None else str(d))
        with np.errstate(all='ignore'):
            res = engine.run(nominal, alg, sig, cfg, secondary_switch=(moved.secondary, n0))
        t, v = metrics.emse_linear(res.e, res.eta, nominal.fs, metrics.CHANGE_STEP_S)
        res_all[label] = metrics.change_summary(t, v, switch_s, seconds, tail_s)
        sm = np.convolve(v, np.ones(metrics.CHANGE_SMOOTH) / metrics.CHANGE_SMOOTH, mode='same')
        ax.plot(t, metrics.db(sm), label=label, lw=1)
    ax.axvline(switch_s, color='k', lw=0.8, ls=':')
    ax.set_xlabel('time (s)')
    ax.set_ylabel('EMSE (dB)')
    ax.set_title(f'car noise; secondary paths {nominal.name} -> {moved.name} seed '
                 f'{moved.meta.get("seed")} at {switch_s:g} s')
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / 'robust_secondary_switch.png', dpi=110)
    plt.close(fig)
    return {'to': f'{moved.name} seed {moved.meta.get("seed")}', 'switch_s': switch_s,
            'seconds': seconds, 'methods': res_all}


def _plot_table(rows, png):
    from ..plotting import pyplot
    plt = pyplot()

    sets = sorted({r['set'] for r in rows})
    kinds = ['nominal', 'robust', 'exact']
    fig, ax = plt.subplots(figsize=(7, 4))
    w = 0.25
    for i, k in enumerate(kinds):
        vals = [np.mean(next(r['nr_db'] for r in rows if r['set'] == s and r['decnet'] == k))
                for s in sets]
        ax.bar(np.arange(len(sets)) + (i - 1) * w, vals, w, label=f'{k} DecNet')
    ax.set_xticks(np.arange(len(sets)), sets)
    ax.set_ylabel('NR, mean over mics (dB)')
    ax.set_title('decnet_lms on held-out secondary paths')
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
