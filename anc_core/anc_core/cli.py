"""The ``anc`` command line: parses arguments and calls the library, nothing more.

    anc paths build {room,freefield,room-moved,room-far,room-far-moved} --out FILE.npz
    anc paths show FILE.npz [--png OUT.png]
    anc paths import --out FILE.npz --fs HZ --Lp N --Ls N --primary SRC.. --secondary SRC..
    anc run --algorithm NAME --paths SET --noise KIND --seconds S --seed N --out DIR
            [--secondary-model paths|identify|FILE] [--secondary-change SPEC@S]
    anc identify --paths SET --seconds T [--noise KIND] [--aux-db DB] --out MODEL.npz
    anc compare [--paths SET] [--seconds S] [--out DIR]      # NR table, all algorithms
    anc train decnet --paths SET [SET ...] --out DIR [--epochs N] [--seed N]
    anc train deep_manc --paths SET --noise KIND --out DIR [--epochs N] [--seed N]
    anc experiment fig4 --out DIR [--quick] [--paths SET] [--channel K]
    anc experiment fig5 --out DIR [--runs N] [--quick] [--paths SET]
    anc experiment fig6 --out DIR [--quick] [--paths SET] [--switch-to SET]
    anc experiment robust --out DIR [--quick] [--paths SET]
    anc experiment selfcal --out DIR [--quick]
    anc experiment cabin --out DIR [--quick] [--sets cabin4,cabin8]
    anc experiment nonlinear --out DIR [--quick] [--part sets|literature|all]
    anc sweep SPEC.yaml --out DIR [--workers N | --scheduler tcp://HOST:PORT] [--resume]
    anc sweep report DIR
    anc launch [--algorithm NAME] [--seconds S] [--record BAG]   # the ROS 2 graph; S 0: until
                                                                 # Ctrl-C
    anc bag info BAG | anc bag repair BAG
    anc replay BAG [--rate R] [--pace session|log] [--topics T ...] [--loop]
    anc rerun BAG --algorithm NAME --out BAG2
    anc analyze BAG --out DIR [--wav]
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.metadata
import json
import os
import pathlib
import sys

import numpy as np

from . import controllers, engine, importer_cli, metrics, noise, paths, pathsets, plant
from . import loudspeaker as loudspeaker_mod
from .argtypes import (
    MAX_SECONDS,
    SEED,
    check_out_dir,
    finite_float,
    float_in,
    int_in,
    positive_int,
)
from .controllers import ControllerConfig, ControllerError
from .deep_manc import cli as deep_manc_cli
from .experiments import cli as experiments_cli
from .jsonio import json_safe, write_json
from .plant import FrameError


def _add_controller_args(p: argparse.ArgumentParser):
    p.add_argument('--mu', type=finite_float, default=None,
                   help='step size (default: the algorithm\'s own)')
    p.add_argument('--L', type=int_in(1, 4096), default=160, help='control filter taps')
    p.add_argument('--normalized', action='store_true', help='normalized step (NFxLMS)')
    p.add_argument('--leakage', type=finite_float, default=None,
                   help='leakage in [0, 1) (default: the algorithm\'s own)')
    p.add_argument('--whiten', type=int_in(0, 64), default=None,
                   help='dc_fxlms / c_fxlms: order of the reference whitening learned from '
                        'its first second (default 8; 0 = none)')
    p.add_argument('--adapt-band', default='',
                   help="decnet_lms / inverse_fxlms: auto, off or LO-HI in Hz (default: "
                        "auto for decnet_lms, off for inverse_fxlms)")
    p.add_argument('--frame-size', type=int_in(1, 4096), default=None,
                   help='samples per drive/adapt frame (default 1 = per-sample; 32, the '
                        "graph's, for anc run with a secondary model other than paths or a "
                        'secondary change)')
    p.add_argument('--decnet-target', default='',
                   choices=('', 'delay', 'crosstalk', 'allpass', 'equalize', 'auto'),
                   help="decnet_lms / inverse_fxlms: what S * decoupler is designed to be, "
                        "delay (z^-tau I, the paper's), crosstalk (z^-tau diag(s_kk)), allpass "
                        "(z^-tau diag(all-pass part of s_kk)), equalize (z^-tau diag(s_kk "
                        "flattened down to -10 dB): fast convergence near the bound; "
                        "decnet_lms's default) or auto (the highest structure bound on the "
                        "model)")
    p.add_argument('--decnet-update', default='', choices=('', 'delay', 'decoupled', 'diagonal'),
                   help='decnet_lms / inverse_fxlms: the LMS update, delay (Eq. (18)), '
                        'decoupled (FxLMS through the measured decoupled plant G) or diagonal '
                        '(through G_kk); default: delay with the delay target, else decoupled')
    p.add_argument('--tau', type=int_in(0, 4096), default=None,
                   help='modelling delay of decnet_lms / inverse_fxlms (default: from the '
                        'model or the path set)')
    p.add_argument('--model-dir', default=None,
                   help='DecNet checkpoint directory (default: cached, trained on first use)')
    p.add_argument('--allow-model-mismatch', action='store_true',
                   help='accept a DecNet trained for another path set')


def loudspeaker_spec(text: str) -> str:
    """argparse type of --loudspeaker: the spec, checked (anc_core.loudspeaker)."""
    from .loudspeaker import LoudspeakerError, parse

    try:
        parse(text)
    except LoudspeakerError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _add_loudspeaker_arg(p: argparse.ArgumentParser):
    p.add_argument('--loudspeaker', type=loudspeaker_spec, default='',
                   help="the plant's loudspeakers: sef:ETA2, tanh:A,B or clip:V, placed at "
                        "the set's reference drive u_ref (@Nx: drive at N x u_ref; @abs: f "
                        "as written; @abs:U: scale U); default linear. The controller knows "
                        "the curve with --secondary-model paths")


def _add_model_args(p: argparse.ArgumentParser):
    p.add_argument('--secondary-model', default='paths',
                   help="the controller's secondary-path model: paths (the plant's own, "
                        "the paper's known S), identify (measured by the controller with "
                        "auxiliary noise, tracked online), or a path-set spec or .npz (a "
                        "stale calibration); anything but paths runs the graph's runtime")
    p.add_argument('--secondary-change', default='',
                   help="the plant's secondary paths change: SPEC@SECONDS (a path set: "
                        "built-in, NAME~SEED or .npz), delay:N@SECONDS or gain:DB@SECONDS")
    p.add_argument('--identify-seconds', type=float_in(0.5, 600), default=10.0,
                   help='identify: seconds of auxiliary noise at start-up, at most (it stops '
                        'once every path is predicted within -40 dB)')
    p.add_argument('--aux-db', type=float_in(-60, 0), default=-20.0,
                   help='identify: auxiliary noise at the mics relative to the error (dB)')


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='anc', description='DecNet-LMS active noise control')
    sub = ap.add_subparsers(dest='cmd', required=True)

    p_paths = sub.add_parser('paths', help='build or inspect path sets')
    psub = p_paths.add_subparsers(dest='paths_cmd', required=True)
    b = psub.add_parser('build', help='write a built-in path set to .npz')
    b.add_argument('name', choices=pathsets.BUILTIN_NAMES)
    b.add_argument('--out', required=True)
    b.add_argument('--seed', type=int, default=None,
                   help='jitter every position by up to 5 cm (default: the canonical layout)')
    s = psub.add_parser('show', help='describe a path set (and plot it)')
    s.add_argument('file', help='.npz file or built-in name')
    s.add_argument('--png', default=None)
    importer_cli.add(psub)

    r = sub.add_parser('run', help='one offline closed-loop session')
    r.add_argument('--algorithm', required=True,
                   help=f'one of {", ".join(controllers.available())}')
    r.add_argument('--paths', default='room', help='built-in name or .npz file')
    r.add_argument('--noise', default='white', help=f'one of {", ".join(noise.KINDS)}')
    r.add_argument('--seconds', type=float_in(0, MAX_SECONDS, open_lo=True), default=10.0)
    r.add_argument('--seed', type=SEED, default=0)
    r.add_argument('--eta-db', type=float_in(-200, 0), default=-40.0,
                   help='background noise power relative to each mic\'s disturbance (dB); '
                        '-inf for none')
    _add_controller_args(r)
    _add_model_args(r)
    _add_loudspeaker_arg(r)
    r.add_argument('--out', required=True)

    idp = sub.add_parser('identify', help='measure the secondary paths of a simulated plant '
                                          'with auxiliary noise, the primary noise present')
    idp.add_argument('--paths', default='room', help='the plant: built-in, NAME~SEED or .npz')
    idp.add_argument('--noise', default='white', help=f'one of {", ".join(noise.KINDS)}')
    idp.add_argument('--seconds', type=float_in(0.5, 600), default=3.0,
                     help='seconds of auxiliary noise')
    idp.add_argument('--aux-db', type=float_in(-60, 0), default=-20.0,
                     help='auxiliary noise at the loudest mic relative to its error level')
    idp.add_argument('--seed', type=SEED, default=0)
    idp.add_argument('--eta-db', type=float_in(-200, 0), default=-40.0)
    idp.add_argument('--out', required=True, help='the model, a path-set .npz')

    c = sub.add_parser('compare', help='NR table of every algorithm on one session')
    c.add_argument('--paths', default='room')
    c.add_argument('--noise', default='white')
    c.add_argument('--seconds', type=float_in(0, MAX_SECONDS, open_lo=True), default=60.0)
    c.add_argument('--seed', type=SEED, default=0)
    c.add_argument('--eta-db', type=float_in(-200, 0), default=-40.0)
    c.add_argument('--algorithms', default=None, help='comma-separated (default: all)')
    _add_controller_args(c)
    _add_loudspeaker_arg(c)
    c.add_argument('--out', default=None)

    t = sub.add_parser('train', help='train a network offline')
    tsub = t.add_subparsers(dest='net', required=True)
    td = tsub.add_parser('decnet', help='train DecNet for a path set (Fig. 3, Eq. (15))')
    td.add_argument('--paths', nargs='+', default=['room'],
                    help='path set(s); several: one robust DecNet over all of them (the '
                         'first is the nominal one)')
    td.add_argument('--out', required=True)
    td.add_argument('--epochs', type=int_in(1, 10000), default=30)
    td.add_argument('--seed', type=SEED, default=0)
    td.add_argument('--D', type=int_in(1, 4096), default=32,
                    help='input taps per sub-network')
    td.add_argument('--H', type=int_in(1, 65536), default=512, help='hidden sigmoid units')
    td.add_argument('--tau', type=int_in(0, 4096), default=None,
                    help='target delay (default: the primary direct-path delay - 1 for the '
                         'delay target, else the delay of the highest structure bound)')
    td.add_argument('--target', choices=('delay', 'crosstalk', 'allpass', 'equalize'),
                    default='delay',
                    help="what S * DecNet is trained to equal: delay (z^-tau I, the paper's; "
                         "default), crosstalk, allpass or equalize (decnet_lms's default; "
                         "docs/models.md)")
    td.add_argument('--init', choices=('linear', 'random'), default='linear')
    deep_manc_cli.add_train(tsub)

    e = sub.add_parser('experiment', help='reproduce a figure of the paper')
    esub = e.add_subparsers(dest='exp', required=True)
    f4 = esub.add_parser('fig4', help='modeling error vs L, theory and simulation')
    f4.add_argument('--out', required=True)
    f4.add_argument('--quick', action='store_true')
    f4.add_argument('--seed', type=int, default=0)
    f4.add_argument('--paths', default='room', help='built-in name or .npz file')
    f4.add_argument('--channel', type=positive_int, default=1,
                    help='which channel k (p_k, s_kk), from 1')
    f5 = esub.add_parser('fig5', help='EMSE learning curves, white noise, all methods')
    f5.add_argument('--out', required=True)
    f5.add_argument('--runs', type=positive_int, default=20)
    f5.add_argument('--quick', action='store_true')
    f5.add_argument('--seconds', type=float_in(0, MAX_SECONDS, open_lo=True), default=None)
    f5.add_argument('--paths', default='room', help='built-in name or .npz file')
    f5.add_argument('--workers', type=int_in(1, 1024), default=None,
                    help='local worker processes for the runs (default: every core)')
    rb = esub.add_parser('robust', help='robust DecNet over jittered secondary paths: '
                                        'held-out sets and a secondary-path change')
    rb.add_argument('--out', required=True)
    rb.add_argument('--paths', default='room', help='built-in name (jittered by seed)')
    rb.add_argument('--quick', action='store_true')
    sc = esub.add_parser('selfcal', help='every controller with the exact, a stale and an '
                                         'identified secondary-path model; a change at 35 s')
    sc.add_argument('--out', required=True)
    sc.add_argument('--quick', action='store_true')
    sc.add_argument('--workers', type=int_in(1, 1024), default=None,
                    help='local worker processes (default: every core)')
    sc.add_argument('--algorithms', default=None,
                    help='comma-separated (default: dc_fxlms, c_fxlms, inverse_fxlms, '
                         'decnet_lms)')
    experiments_cli.add_fig6(esub)
    experiments_cli.add_cabin(esub)
    experiments_cli.add_nonlinear(esub)
    sw = sub.add_parser('sweep', help='a study: the product of axes in SPEC.yaml, on local '
                                      'workers or a Dask cluster; `anc sweep report DIR`')
    sw.add_argument('spec', help="SPEC.yaml, or 'report'")
    sw.add_argument('dir', nargs='?', help='with report: the sweep directory')
    sw.add_argument('--out', help='the sweep directory (results.parquet, sweep.json)')
    g = sw.add_mutually_exclusive_group()
    g.add_argument('--workers', type=int_in(1, 1024), default=None,
                   help='local worker processes (default: the number of cores)')
    g.add_argument('--scheduler', default=None, help='tcp://HOST:PORT of a Dask scheduler')
    sw.add_argument('--resume', action='store_true',
                    help='continue a sweep in --out (the default when it exists)')
    # Commands of other packages (the ROS side: launch, param, bag, replay, rerun, analyze)
    # register themselves through the 'anc.commands' entry point, so that this package
    # imports none of them.
    for ep in sorted(importlib.metadata.entry_points(group='anc.commands'),
                     key=lambda ep: ep.name):
        try:
            register = ep.load()
        except ImportError:  # the ROS side is not importable here: the core CLI still is
            continue
        register(sub, _add_controller_args, _config)
    return ap


def _config(a) -> ControllerConfig:
    return ControllerConfig(L=a.L, mu=a.mu, normalized=a.normalized, leakage=a.leakage,
                            whiten=a.whiten, tau=a.tau, model_dir=a.model_dir,
                            adapt_band=a.adapt_band, decnet_target=a.decnet_target,
                            decnet_update=a.decnet_update,
                            allow_model_mismatch=a.allow_model_mismatch)


def summarize(res: engine.RunResult, extra: dict | None = None) -> dict:
    t, emse = metrics.emse_linear(res.e, res.eta, res.fs)
    nr = metrics.nr_db(res.d, res.e)
    out = {'algorithm': res.algorithm, 'mu': res.mu, 'normalized': res.normalized,
           'frame_size': res.frame_size,
           'seconds': res.seconds, 'fs': res.fs,
           'nr_db': [round(float(v), 3) for v in nr],
           'nr_db_all_mics': round(float(metrics.nr_db(res.d.reshape(1, -1, order='F'),
                                                       res.e.reshape(1, -1, order='F'))[0]), 3),
           'steady_state_emse_db': round(metrics.steady_state_db(emse), 3),
           'convergence_time_s': metrics.convergence_time(t, emse),
           'emse_db': {'step_s': 0.01, 'values': [round(float(v), 2) for v in
                                                  metrics.db(emse)]},
           'realtime_factor': round(res.realtime_factor, 1),
           'macs_per_sample': res.macs_per_sample}
    ls = res.loudspeaker
    if ls is not None:  # the plant's curve and where the drives sat against it
        out['loudspeaker'] = {**ls.summary(), **ls.drive_ratio(res.u)}
    out.update(divergence(res))
    if res.seconds >= 180:  # long runs: does the steady state hold? (EMSE, 1-s windows)
        tw, ew = metrics.emse_linear(res.e, res.eta, res.fs, 1.0)
        out['emse_windows_db'] = {
            '60-120 s': round(float(metrics.db(np.mean(ew[(tw >= 60) & (tw < 120)]))), 2),
            'last 60 s': round(float(metrics.db(np.mean(ew[tw >= res.seconds - 60]))), 2)}
    out.update(extra or {})
    return json_safe(out)


def divergence(res: engine.RunResult) -> dict:
    """The divergence rule: a run diverged when any output is not finite, or when the
    error power over its last 10 % is more than 0.1 dB above what the mic hears without
    control there (d + eta: louder than no control) on any mic."""
    finite = all(np.all(np.isfinite(getattr(res, k))) for k in ('e', 'u'))
    if not finite:
        return {'diverged': True, 'diverged_why': 'non-finite drive or error samples'}
    # against what the mics hear without control (d + eta), with 0.1 dB of tolerance
    nr = metrics.nr_db(res.d + res.eta, res.e)
    worse = [k + 1 for k, v in enumerate(nr) if v < -0.1]
    if worse:
        return {'diverged': True, 'diverged_why': f'louder than no control at mic(s) '
                                                   f'{worse} over the last 10 %'}
    return {'diverged': False}


def make_out_dir(out: pathlib.Path):
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f'--out {out}: cannot create it ({exc.strerror})') from None


def cmd_run(a) -> int:
    ps = pathsets.resolve(a.paths)
    n = int(round(a.seconds * ps.fs))
    sig = plant.make_signals(ps, a.noise, n, a.seed, a.eta_db)
    cfg = _config(a)
    out = check_out_dir(a.out)  # created once the run has succeeded, not before
    guard = None
    events = []
    modelled = a.secondary_model != 'paths' or bool(a.secondary_change)
    if a.frame_size is None:
        a.frame_size = 32 if modelled else 1
    graph_runtime = a.frame_size > 1 or modelled
    with np.errstate(all='ignore'):
        if graph_runtime:  # the graph's runtimes: guard, clip, back-offs, self-calibration
            from . import identify
            res, rt = engine.run_guarded(
                ps, a.algorithm, sig, cfg, frame_size=a.frame_size,
                secondary_model=a.secondary_model, secondary_change=a.secondary_change,
                identify_cfg=identify.IdentifyConfig(seconds=a.identify_seconds,
                                                     aux_db=a.aux_db),
                loudspeaker=a.loudspeaker)
            guard = {k: int(v) for k, v in rt.stats.items()}
            res.leakage = rt.ctrl.leakage if rt.ctrl else 0.0
            events = [ev.as_dict() for ev in rt.events if ev.kind in EVENTS_KEPT]
        else:  # per sample: the fused compiled loop (no guard; divergence is detected)
            res = engine.run(ps, a.algorithm, sig, cfg, frame_size=a.frame_size,
                             loudspeaker=a.loudspeaker)
    summary = summarize(res, {'paths': {'name': ps.name, 'sha256': ps.digest()},
                              'noise': a.noise, 'seed': a.seed, 'eta_db': a.eta_db,
                              'L': cfg.L, 'leakage': res.leakage,
                              'secondary_model': a.secondary_model,
                              'secondary_change': a.secondary_change,
                              'runtime': 'guarded (as the graph)' if guard is not None else
                              'fused engine, unguarded', 'guard': guard, 'events': events})
    with np.errstate(over='ignore'):
        arrays = {k: getattr(res, k).astype(np.float32) for k in ('x', 'd', 'e', 'u', 'eta')}
    make_out_dir(out)
    if all(np.all(np.isfinite(v)) for v in arrays.values()):
        np.savez(out / 'signals.npz', **arrays, fs=np.int64(ps.fs))
    else:  # never a NaN/Inf in a file: the summary says why there are no signals
        (out / 'signals.npz').unlink(missing_ok=True)
        summary['signals'] = 'not written: samples beyond float32 range or not finite'
        if not summary['diverged']:
            summary.update(diverged=True, diverged_why='samples beyond float32 range')
    write_json(out / 'summary.json', summary)
    for ev in events:
        if ev['event'] in ('identified', 'change_detected'):
            print('  ' + ', '.join(f'{k} {v}' for k, v in ev.items()))
    win = summary.get('emse_windows_db')
    ls = summary['loudspeaker']
    print(f'{a.algorithm}: NR per mic {summary["nr_db"]} dB (last 10 %), steady EMSE '
          f'{summary["steady_state_emse_db"]} dB'
          + (f', EMSE 60-120 s {win["60-120 s"]} dB, last 60 s {win["last 60 s"]} dB'
             if win else '')
          + ('' if ls['linear'] else f', loudspeaker {ls["spec"]} at u_ref '
             f'{ls.get("u_ref", 0):.4g}: RMS(u)/knee {ls["rms_over_knee"]:.3f}')
          + f', {summary["realtime_factor"]}x real time -> {out}')
    if guard and guard.get('guard_trips'):
        print(f'anc: the guard tripped {guard["guard_trips"]} times and backed the step off '
              f'{guard.get("back_offs", 0)} times (mu now {res.mu:g}); see summary.json',
              file=sys.stderr)
    if summary['diverged']:
        print(f'anc: {a.algorithm} diverged: {summary["diverged_why"]} (mu {res.mu:g} too '
              f'large?); exit 3', file=sys.stderr)
        return 3
    return 0


def cmd_selfcal(a) -> int:
    from .experiments import selfcal

    algs = tuple(a.algorithms.split(',')) if a.algorithms else selfcal.CONTROLLERS
    for alg in algs:
        if alg not in controllers.REGISTRY:
            raise ControllerError(f'unknown algorithm {alg!r}: valid ones are '
                                  f'{", ".join(controllers.available())}')
    s = selfcal.run(a.out, quick=a.quick, workers=a.workers, algorithms=algs)
    for r in s['identification']:
        print(f'identify {r["plant"]:<9} {r["noise"]:<6} {r["seconds"]:>4g} s: worst path '
              f'{r["worst_misalignment_db"]:6.1f} dB (fit SNR {r["snr_db"]} dB)')
    print(f'{"plant":<14} {"algorithm":<14} ' + ' '.join(f'{m:>9}' for m in
                                                         ('exact', 'stale', 'identify')))
    keys = list(dict.fromkeys((r['plant'], r['algorithm']) for r in s['startup']))
    for pl, alg in keys:
        v = {r['model']: r for r in s['startup'] if (r['plant'], r['algorithm']) == (pl, alg)}
        cells = ['-' if m not in v else 'error' if v[m]['error'] else
                 f'{v[m]["nr_db_mean"]:.2f}' for m in ('paths', 'stale', 'identify')]
        print(f'{pl:<14} {alg:<14} ' + ' '.join(f'{c:>9}' for c in cells))
    for r in s['change']:
        if r['error']:
            print(f'change {r["change"]}, {r["algorithm"]} ({r["model"]}): {r["error"]}')
            continue
        print(f'change {r["change"]:<8} {r["algorithm"]:<14} {r["model"]:<9} before '
              f'{r["nr_before_db"]:6.2f} dB, end {r["nr_end_db"]:6.2f} dB'
              + (f' (exact model of the new paths: {r["nr_exact_after_db"]:.2f} dB)'
                 if r['nr_exact_after_db'] is not None else '')
              + f', back within 3 dB after {r["recovery_s"]} s'
              + (f' ({r["recovery_vs_exact_s"]} s of the lower)'
                 if r['nr_exact_after_db'] is not None else '')
              + f', louder than off for {r["louder_s"]} s at most'
              + (f', DecNet retrained and landed after {r["retrained_landed_after_s"]} s'
                 if r['retrained_landed_after_s'] is not None else ''))
    print(f'-> {a.out}')
    return 0


EVENTS_KEPT = ('identified', 'change_detected', 'swap', 'guard_trip', 'back_off', 'hold',
               'build_failed')


def cmd_identify(a) -> int:
    from . import identify

    ps = pathsets.resolve(a.paths)
    out = pathlib.Path(a.out)
    if out.suffix != '.npz':
        raise ValueError(f'--out {out}: the model is a path-set file: name it *.npz')
    model, ev, mis = identify.identify_offline(
        ps, a.noise, a.seconds, a.seed, identify.IdentifyConfig(aux_db=a.aux_db),
        eta_db=a.eta_db)
    meta = dict(model.meta, name=out.stem, plant=ps.name, plant_sha256=ps.digest(),
                noise=a.noise, misalignment_db=np.round(mis, 2).tolist())
    model = paths.PathSet(model.primary, model.secondary, model.fs, meta)
    model.save(out)
    print(f'identified {ps.name!r} ({a.noise} noise present) in {ev.seconds:g} s of '
          f'auxiliary noise {a.aux_db:g} dB below the error: S_hat {model.secondary.shape}, '
          f'fit SNR {ev.snr_db} dB, bulk delays: secondary {ev.secondary_delay}, primary '
          f'{ev.primary_delay} samples')
    for k in range(ps.K):
        print('  ' + '  '.join(f's{k + 1}{m + 1} {mis[k, m]:6.1f} dB' for m in range(ps.K))
              + '  (misalignment against the plant)')
    print(f'-> {out}')
    return 0


def compare(ps: paths.PathSet, sig: plant.Signals, algorithms: list[str],
            cfg: ControllerConfig, frame_size: int = 1, loudspeaker: str = '') -> list[dict]:
    rows = []
    for alg in algorithms:
        res = engine.run(ps, alg, sig, cfg, frame_size=frame_size, loudspeaker=loudspeaker)
        rows.append(summarize(res))
    return rows


def format_table(rows: list[dict]) -> str:
    K = len(rows[0]['nr_db'])
    head = (f'{"algorithm":<12} {"mu":>9} ' + ' '.join(f'{"NR mic" + str(k + 1):>9}'
                                                       for k in range(K))
            + f' {"EMSE dB":>9} {"t_conv s":>8} {"MAC/smp":>8} {"x realtime":>10}')
    lines = [head, '-' * len(head)]
    for r in rows:
        lines.append(f'{r["algorithm"]:<12} {r["mu"]:>9.3g} '
                     + ' '.join(f'{v:>9.2f}' for v in r['nr_db'])
                     + f' {r["steady_state_emse_db"]:>9.2f} {r["convergence_time_s"]:>8.2f}'
                     f' {r["macs_per_sample"]:>8d} {r["realtime_factor"]:>10.0f}')
    return '\n'.join(lines)


def cmd_compare(a) -> int:
    ps = pathsets.resolve(a.paths)
    algs = a.algorithms.split(',') if a.algorithms else controllers.available()
    for alg in algs:
        if alg not in controllers.REGISTRY:
            raise ControllerError(f'unknown algorithm {alg!r}: valid ones are '
                                  f'{", ".join(controllers.available())}')
    n = int(round(a.seconds * ps.fs))
    sig = plant.make_signals(ps, a.noise, n, a.seed, a.eta_db)
    a.frame_size = a.frame_size or 1
    if not a.algorithms and loudspeaker_mod.parse(a.loudspeaker).linear:
        algs = [g for g in algs if g != 'oracle_inverse']  # it needs a curve to invert
    rows = compare(ps, sig, algs, _config(a), a.frame_size, a.loudspeaker)
    print(f'paths {ps.name} ({ps.digest()[:12]}), noise {a.noise}, {a.seconds:g} s, '
          f'seed {a.seed}, eta {a.eta_db:g} dB, L {a.L}, frame {a.frame_size}; '
          f'NR over the last 10 %')
    print(format_table(rows))
    if a.out:
        out = pathlib.Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / 'compare.json', rows)
        (out / 'compare.txt').write_text(format_table(rows) + '\n')
    return 0


def cmd_train_decnet(a) -> int:
    from .decnet import train

    sets = [pathsets.resolve(p) for p in a.paths]
    ps, also = sets[0], tuple(sets[1:])
    train.check_sets(ps, also)
    if a.tau is not None:
        tau = a.tau
    elif a.target == 'delay':
        tau = min(train.default_tau(o) for o in sets)
    else:
        from . import structure
        tau = structure.target_tau(ps, a.target, D=a.D)['tau']
    try:
        cfg = train.default_config(ps, D=a.D, H=a.H, tau=tau, target=a.target)
    except ValueError as exc:
        raise SystemExit(f'anc train decnet: {exc}') from None
    tc = train.TrainConfig(epochs=a.epochs, seed=a.seed)
    model, info = train.train(ps, cfg, tc, init=a.init, also=also)
    out = train.save(model, info, ps, a.out, also=also)
    meta = json.loads((out / 'decnet.json').read_text())
    rep = meta['decoupling_db']
    print(f'DecNet (K={cfg.K}, D={cfg.D}, H={cfg.H}, tau={cfg.tau}, target {cfg.target}) '
          f'for {ps.name!r}: '
          f'validation loss {info["best_val_db"]:.2f} dB after {info["epochs_run"]} epochs '
          f'({info["train_seconds"]} s); held-out direct residual '
          f'{rep["direct_residual_db"]} dB, crosstalk {rep["crosstalk_db"]} dB -> {out}')
    for t in meta.get('trained_on', [])[1:]:
        r = t['decoupling_db']
        print(f'  also trained on {t["name"]!r} ({t["sha256"][:12]}): direct residual '
              f'{r["direct_residual_db"]} dB, crosstalk {r["crosstalk_db"]} dB')
    dp = meta['decoupled_plant']
    print(f'decoupled plant S * DecNet: {dp["stability"]} (plot: {out / "decoupling.png"})')
    return 0


def cmd_sweep(a) -> int:
    from . import sweep

    if a.spec == 'report':
        if not a.dir:
            raise ValueError('anc sweep report DIR: say which sweep directory')
        print(sweep.report(a.dir))
        print(f'-> {pathlib.Path(a.dir) / "report.txt"}, nr_vs_mu.png, '
              f'convergence_vs_emse.png')
        return 0
    if a.dir or not a.out:
        raise ValueError('anc sweep SPEC.yaml --out DIR [--workers N | --scheduler ADDR]')
    spec = sweep.Spec.load(a.spec)
    print(f'anc sweep: {sweep.describe(spec)}', flush=True)
    c = sweep.run(spec, a.out, workers=a.workers, scheduler=a.scheduler)
    print(f'anc sweep: {c["ran"]} cells run ({c["failed"]} failed), {c["skipped"]} already '
          f'done -> {pathlib.Path(a.out) / "results.parquet"}')
    return 0 if not c['failed'] else 4


def _decnet_words(ps) -> str | None:
    """What the cached default DecNet's report says of the LMS of Eq. (18), if cached."""
    from .decnet import config

    try:
        d = config.cached_model_dir(ps)
    except ValueError:
        return None
    if d is None:
        return None
    from . import decoupling
    from .decnet import checkpoint

    try:
        net = checkpoint.load(d, ps)
    except checkpoint.CheckpointError:
        return None
    dp = net.meta.get('decoupled_plant') if net.meta.get('paths_sha256') == ps.digest() \
        else None  # measured at training (or recorded at the first build)
    dp = dp or decoupling.summary(decoupling.decoupled_plant(net, ps))
    return None if not dp else f'  DecNet (cached, {d.name}): {dp["stability"]}'


def _dispatch(a) -> int:
    if hasattr(a, 'func'):  # commands wired by their own modules (and other packages)
        return a.func(a)
    if a.cmd == 'experiment' and a.exp in ('fig4', 'fig5', 'robust'):
        check_out_dir(a.out)  # the inputs first: the experiment makes --out at its start
        pathsets.resolve(a.paths)
    if a.cmd == 'paths' and a.paths_cmd == 'build':
        ps = pathsets.builtin(a.name, seed=a.seed)
        print(f'wrote {ps.save(a.out)}')
        print(paths.describe(ps))
    elif a.cmd == 'paths' and a.paths_cmd == 'show':
        ps = pathsets.resolve(a.file)
        print(paths.describe(ps))
        words = _decnet_words(ps)
        print(words or '  DecNet: none cached for this set (decnet_lms trains one on first '
                       'use; `anc train decnet` reports its decoupled plant)')
        if a.png:
            print(f'wrote {paths.plot(ps, a.png)}')
    elif a.cmd == 'run':
        return cmd_run(a)
    elif a.cmd == 'identify':
        return cmd_identify(a)
    elif a.cmd == 'compare':
        return cmd_compare(a)
    elif a.cmd == 'train' and a.net == 'decnet':
        return cmd_train_decnet(a)
    elif a.cmd == 'experiment' and a.exp == 'fig5':
        from .experiments import fig5
        s = fig5.run(a.out, runs=a.runs, quick=a.quick, seconds=a.seconds,
                     paths_name=a.paths, workers=a.workers)
        for alg, m in s['methods'].items():
            print(f'{alg:<14} mu {m["mu"] if m["mu"] else "-":<10} steady EMSE '
                  f'{m["steady_state_emse_db"]:7.2f} dB ({m["above_wiener_db"]:+.2f} vs '
                  f'Wiener), within 3 dB after {m["time_to_3db_s"]} s')
        print(f'-> {a.out}')
    elif a.cmd == 'sweep':
        return cmd_sweep(a)
    elif a.cmd == 'experiment' and a.exp == 'robust':
        from .experiments import robust
        s = robust.run(a.out, base=a.paths, quick=a.quick)
        for r in s['held_out_table']:
            print(f'{r["set"]:<16} {r["decnet"]:<8} NR {r["nr_db"]} dB, direct residual '
                  f'{r["direct_residual_db"]} dB, crosstalk {r["crosstalk_db"]} dB')
        sw = s['secondary_switch']
        for m, v in sw['methods'].items():
            print(f'S -> {sw["to"]} at {sw["switch_s"]:g} s: {m:<28} before '
                  f'{v["emse_before_db"]:.2f}, first second after '
                  f'{v["emse_first_second_after_db"]:.2f}, end {v["emse_after_db"]:.2f} dB')
        print(f'-> {a.out}')
    elif a.cmd == 'experiment' and a.exp == 'selfcal':
        return cmd_selfcal(a)
    elif a.cmd == 'experiment' and a.exp == 'fig4':
        from .experiments import fig4
        s = fig4.run(a.out, quick=a.quick, seed=a.seed, paths_name=a.paths,
                     channel=a.channel - 1)
        for r in s['rows']:
            print('  '.join(f'{k} {v:.2f}' if isinstance(v, float) else f'{k} {v}'
                            for k, v in r.items()))
        print(f'max |theory - simulation| {s["max_theory_sim_gap_db"]:.2f} dB -> {a.out}')
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args = []
    if '--ros-args' in argv:
        i = argv.index('--ros-args')
        argv, ros_args = argv[:i], argv[i + 1:]
    out, code = None, None
    try:
        a = build_parser().parse_args(argv)
        a.ros_args = ros_args
        out = _NewOut(a)
        code = _dispatch(a)
        sys.stdout.flush()  # a reader that went away shows here, not at the exit
    except BrokenPipeError:
        # `anc bag info BAG | head`: the reader closed the pipe; end quietly, as a command
        # in a pipeline does (what is left of stdout goes nowhere; 128 + SIGPIPE)
        with contextlib.suppress(OSError, ValueError):  # (a stdout without a descriptor)
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        code = 141
    except (paths.PathSetError, ControllerError, noise.NoiseError, FrameError,
            ValueError, OSError) as exc:
        if os.environ.get('ANC_DEBUG') == '1':
            raise
        print(f'anc: error: {exc}', file=sys.stderr)
        code = 2
    except KeyboardInterrupt:
        print('anc: interrupted', file=sys.stderr)
        code = 130
    except Exception as exc:  # a bug, not bad input: one line, the traceback on demand
        if os.environ.get('ANC_DEBUG') == '1':
            raise
        print(f'anc: internal error: {type(exc).__name__}: {exc} (run with ANC_DEBUG=1 for '
              f'the traceback)', file=sys.stderr)
        code = 1
    finally:
        if out is not None:
            out.settle(code)
    return code


class _NewOut:
    """The ``--out`` of a command that was not there before it ran: if the command ends in an
    error or an interrupt, what it left there is removed, so that no half-written output
    looks like a result. Kept: 0, ``anc run``'s 3 (a diverged run, with its summary) and 141
    (the reader of stdout went away: the files are what the command wrote). ``anc sweep``
    keeps its directory (a sweep resumes from it)."""

    RESULTS = (0, 3, 141)

    def __init__(self, a):
        p = getattr(a, 'out', None)
        self.path = pathlib.Path(p) if p and a.cmd != 'sweep' and not \
            os.path.lexists(p) else None

    def settle(self, code):
        if self.path is None or code in self.RESULTS or not os.path.lexists(self.path):
            return
        import shutil

        if self.path.is_dir() and not self.path.is_symlink():
            shutil.rmtree(self.path, ignore_errors=True)
        else:
            self.path.unlink(missing_ok=True)
        print(f'anc: {self.path}: removed what the failed command had written there',
              file=sys.stderr)


if __name__ == '__main__':
    sys.exit(main())
