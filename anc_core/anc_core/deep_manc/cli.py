"""``anc train deep_manc`` and ``anc experiment fig6``: argument parsing, then the library.

    anc train deep_manc --paths {room,freefield,FILE.npz} --noise {white,car,...} --out DIR
                        [--epochs N] [--seed N]
    anc experiment fig6 --out DIR [--quick] [--seconds S] [--switch S] [--seed N]
                        [--paths SET] [--switch-to SET]
"""

from __future__ import annotations

from ..argtypes import positive_float, positive_int


def add_train(tsub):
    """Add ``train deep_manc`` to the ``train`` subparsers."""
    t = tsub.add_parser('deep_manc', help='train the fixed Deep MANC controller for a path '
                                          'set and a noise type')
    t.add_argument('--paths', default='room', help='built-in name or .npz file')
    t.add_argument('--noise', default='car', help='white, car, tonal or wav:PATH (default: '
                                                  'car, the noise of Fig. 6)')
    t.add_argument('--out', required=True)
    t.add_argument('--epochs', type=positive_int, default=None,
                   help='at most this many epochs (early stop on validation; default 100)')
    t.add_argument('--seed', type=int, default=0)
    t.set_defaults(func=cmd_train)
    return t


def add_experiment(esub):
    """Add ``experiment fig6`` to the ``experiment`` subparsers."""
    f = esub.add_parser('fig6', help='EMSE curves, car noise, primary path change')
    f.add_argument('--out', required=True)
    f.add_argument('--quick', action='store_true', help='10 s, switch at 3.5 s')
    f.add_argument('--seconds', type=positive_float, default=None,
                   help='session length (default 70, --quick 10)')
    f.add_argument('--switch', type=positive_float, default=None,
                   help='time of the path change in s (default 35, --quick 35 %% of the run)')
    f.add_argument('--seed', type=int, default=0)
    f.add_argument('--paths', default='room', help='built-in name or .npz file')
    f.add_argument('--switch-to', default=None,
                   help='path set whose primary paths take over at the switch (default: '
                        'room-moved for room, room-far-moved for room-far; required for '
                        'any other set)')
    f.add_argument('--model-dir', default=None,
                   help='Deep MANC checkpoint (default: the cached one, trained on car noise)')
    f.add_argument('--fig5-summary', default=None,
                   help='take the step sizes from this fig5_summary.json (default: each '
                        'controller\'s default step)')
    f.set_defaults(func=cmd_fig6)
    return f


def cmd_train(a) -> int:
    import dataclasses

    from .. import paths
    from . import train

    ps = paths.resolve(a.paths)
    cfg = train.default_config(ps)
    kw = {'seed': a.seed} | ({'epochs': a.epochs} if a.epochs else {})
    tc = dataclasses.replace(train.TrainConfig(), **kw)
    model, info = train.train(ps, cfg, tc, noise_kind=a.noise)
    out = train.save(model, info, ps, a.out)
    print(f'Deep MANC ({info["parameters"]} parameters, {info["macs_per_sample"]} MAC/sample, '
          f'latency 0 samples) for {ps.name!r} on {a.noise} noise: validation loss '
          f'{info["best_val_db"]:.2f} dB after {info["epochs_run"]} epochs '
          f'({info["train_seconds"]} s); NR on the validation signal {info["val_nr_db"]} dB '
          f'-> {out}')
    return 0


def cmd_fig6(a) -> int:
    from ..experiments import fig6

    s = fig6.run(a.out, quick=a.quick, seconds=a.seconds, switch_s=a.switch, seed=a.seed,
                 model_dir=a.model_dir, fig5_summary=a.fig5_summary, paths_name=a.paths,
                 switch_to=a.switch_to)
    print(f'path change {s["paths_before"]} -> {s["paths_after"]} at {s["switch_s"]:g} s '
          f'(sample {s["switch_sample"]}); EMSE over {s["steady_window_s"]:g} s windows')
    for alg, m in s['methods'].items():
        mu = f'{m["mu"]:.3g}' if m['mu'] else '-'
        print(f'{alg:<14} mu {mu:<8} before {m["emse_before_db"]:7.2f} dB  after '
              f'{m["emse_after_db"]:7.2f} dB ({m["above_wiener_after_db"]:+.2f} vs Wiener)  '
              f'within 3 dB after {m["recovery_to_3db_s"]} s')
    print(f'-> {a.out}')
    return 0
