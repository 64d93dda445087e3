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
    from ..paths import resolve
    from . import cabin

    sets = [s.strip() for s in a.sets.split(',') if s.strip()]
    for s in sets:
        resolve(s)  # a clear error before any session
    s = cabin.run(a.out, quick=a.quick, seconds=a.seconds, seed=a.seed, sets=sets,
                  workers=a.workers)
    print(cabin.table_md(s))
    print(f'-> {a.out}')
    return 0
