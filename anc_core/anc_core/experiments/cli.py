"""``anc experiment fig6``: argument parsing, then :mod:`anc_core.experiments.fig6`.

    anc experiment fig6 --out DIR [--quick] [--seconds S] [--switch S] [--seed N]
                        [--paths SET] [--switch-to SET]
"""

from __future__ import annotations

from ..argtypes import positive_float


def add_fig6(esub):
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


def cmd_fig6(a) -> int:
    from . import fig6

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


def add_cabin(esub):
    """Add ``experiment cabin`` to the ``experiment`` subparsers."""
    c = esub.add_parser('cabin', help='every controller in the 4-seat car cabin, K = 4 and 8, '
                                      'white and car noise, against the Wiener bound')
    c.add_argument('--out', required=True)
    c.add_argument('--quick', action='store_true', help='10-s sessions')
    c.add_argument('--seconds', type=positive_float, default=None,
                   help='session length (default 240, --quick 10)')
    c.add_argument('--seed', type=int, default=0)
    c.add_argument('--sets', default='cabin4,cabin8',
                   help='comma-separated path sets (default: cabin4,cabin8)')
    c.add_argument('--workers', type=int, default=None,
                   help='local worker processes (default: every core)')
    c.set_defaults(func=cmd_cabin)
    return c


def cmd_cabin(a) -> int:
    from ..pathsets import resolve
    from . import cabin

    sets = [s.strip() for s in a.sets.split(',') if s.strip()]
    for s in sets:
        resolve(s)  # a clear error before any session
    s = cabin.run(a.out, quick=a.quick, seconds=a.seconds, seed=a.seed, sets=sets,
                  workers=a.workers)
    print(cabin.table_md(s))
    print(f'-> {a.out}')
    return 0


def add_nonlinear(esub):
    """Add ``experiment nonlinear`` to the ``experiment`` subparsers."""
    from . import nonlinear as nl

    c = esub.add_parser('nonlinear', help='every controller against saturating loudspeakers '
                                          '(SEF over eta^2 and drive level), with the oracle '
                                          'inverse and the linear Wiener bound')
    c.add_argument('--out', required=True)
    c.add_argument('--part', choices=('sets', 'literature', 'all'), default='all',
                   help='sets: the sets\' sweeps; literature: the single-channel trend '
                        '(default: both)')
    c.add_argument('--quick', action='store_true',
                   help='10-s sessions on room only, eta^2 inf, 5, 3, 1, no level sweep')
    c.add_argument('--seconds', type=positive_float, default=None,
                   help='session length (default 30, cabin4 120; --quick 10)')
    c.add_argument('--seed', type=int, default=0)
    c.add_argument('--sets', default=','.join(nl.SETS), help='comma-separated path sets')
    c.add_argument('--noises', default=','.join(nl.NOISES))
    c.add_argument('--eta2', default=None,
                   help='comma-separated eta^2 values (default inf,10,5,3,2,1,0.5,0.1)')
    c.add_argument('--levels', default=None,
                   help='comma-separated drive levels / u_ref of the sweep at eta^2 0.5 '
                        '(default 0.1,0.2,0.5,1,2; "" for none)')
    c.add_argument('--methods', default=','.join(nl.METHODS))
    c.add_argument('--workers', type=int, default=None,
                   help='local worker processes (default: every core)')
    c.set_defaults(func=cmd_nonlinear)
    return c


def _floats(text: str, what: str) -> tuple:
    import math

    out = []
    for t in (v.strip() for v in text.split(',')):
        if not t:
            continue
        try:
            v = float(t)
        except ValueError:
            raise ValueError(f'--{what}: {t!r} is not a number') from None
        if math.isnan(v) or v <= 0:
            raise ValueError(f'--{what}: values must be > 0 (inf allowed for eta^2), got {t}')
        out.append(v)
    return tuple(out)


def cmd_nonlinear(a) -> int:
    from .. import controllers
    from ..pathsets import resolve
    from . import nonlinear as nl

    sets = [s.strip() for s in a.sets.split(',') if s.strip()]
    noises = [s.strip() for s in a.noises.split(',') if s.strip()]
    methods = [m.strip() for m in a.methods.split(',') if m.strip()]
    for s in sets:
        resolve(s)  # a clear error before any session
    for m in methods:
        alg, sep, how = m.partition(':')
        if alg not in controllers.REGISTRY or (sep and (alg, how) not in nl.VARIANTS):
            raise ValueError(f'--methods: unknown {m!r}; valid: '
                             f'{", ".join(controllers.available())} and the variants '
                             f'{", ".join(a + ":" + h for a, h in nl.VARIANTS)}')
    eta2s = _floats(a.eta2, 'eta2') if a.eta2 else ((float('inf'), 5.0, 3.0, 1.0) if a.quick
                                                  else nl.ETA2)
    levels = _floats(a.levels, 'levels') if a.levels is not None else (
        () if a.quick else nl.LEVELS)
    if a.quick and a.sets == ','.join(nl.SETS):
        sets = ['room']
    if a.part in ('sets', 'all'):
        s = nl.run(a.out, quick=a.quick, seconds=a.seconds, seed=a.seed, sets=sets,
                   noises=noises, eta2s=eta2s, levels=levels, methods=methods,
                   workers=a.workers)
        print(nl.table_md(s))
    if a.part in ('literature', 'all'):
        lit = nl.literature(a.out, seconds=a.seconds or (10.0 if a.quick else 30.0),
                            seed=a.seed, noises=noises)
        print('Single channel (room, mic 1), FxLMS and THF-FxLMS, NMSE over the last 10 %:')
        print((__import__('pathlib').Path(a.out) / 'literature_table.md').read_text())
        del lit
    print(f'-> {a.out}')
    return 0
