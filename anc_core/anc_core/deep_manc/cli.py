"""``anc train deep_manc``: argument parsing, then the library.

    anc train deep_manc --paths {room,freefield,FILE.npz} --noise {white,car,...} --out DIR
                        [--epochs N] [--seed N]
"""

from __future__ import annotations

from ..argtypes import positive_int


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


def cmd_train(a) -> int:
    import dataclasses

    from .. import pathsets
    from . import train

    ps = pathsets.resolve(a.paths)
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
