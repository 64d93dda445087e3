"""``anc paths import``: argument parsing, then :mod:`anc_core.importer`.

    anc paths import --out FILE.npz --fs 2000 --Lp 128 --Ls 32
                     --primary SRC [SRC ...] --secondary SRC [SRC ...]
                     [--mics 0,1] [--source-fs HZ] [--layout taps,mics|mics,taps]
                     [--trim-common-delay] [--name NAME] [--licence TEXT] [--source TEXT]
"""

from __future__ import annotations

import argparse
import sys

from .argtypes import finite_float, positive_int

DESCRIPTION = """\
Import measured impulse responses into a path set.

SRC is one source's responses to every microphone:
  FILE.wav | FILE.flac    one channel per mic, at the file's own rate
  FILE.npy                1-D (one mic) or 2-D array; needs --source-fs
  FILE.mat:VARIABLE       MATLAB v4-v7 or v7.3 variable; needs --source-fs
  FILE.sofa:INDEX         SOFA DataType FIR or FIR-E (GeneralFIR, GeneralFIR-E,
                          SingleRoomMIMOSRIR, ...); the receivers are the mics
SOFA INDEX: for Data.IR (M, R, N) the measurement m; for (M, R, N, E) the emitter e
of measurement 0 when M = 1, or m,e (needed when M > 1).
2-D arrays: the tap axis is the longer one unless --layout says otherwise.
Every path is resampled to --fs (resample_poly, gain kept), optionally trimmed by
the one common delay (--trim-common-delay: the smallest onset over all paths, so
every relative delay is kept), and truncated to --Lp / --Ls taps, with a warning
where a path keeps under 90 % of its energy. An acausal set is refused.
"""


def mic_list(v: str) -> tuple[int, ...]:
    """``'0,2'`` -> (0, 2): distinct 0-based channel indices."""
    try:
        mics = tuple(int(p) for p in v.split(','))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f'not a comma-separated list of 0-based channel indices: {v!r}') from None
    if any(m < 0 for m in mics):
        raise argparse.ArgumentTypeError(f'channel indices must be >= 0, got {v!r}')
    if len(set(mics)) != len(mics):
        raise argparse.ArgumentTypeError(f'a channel is repeated in {v!r}')
    return mics


def add(psub):
    """Add ``paths import`` to the ``paths`` subparsers."""
    p = psub.add_parser('import', help='import measured impulse responses (WAV, FLAC, npy, '
                                       'MAT, SOFA) into a path set',
                        description=DESCRIPTION,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--out', required=True, help='new .npz path set (must not exist)')
    p.add_argument('--fs', type=positive_int, required=True, help='rate of the set (Hz)')
    p.add_argument('--Lp', type=positive_int, required=True, help='primary path taps')
    p.add_argument('--Ls', type=positive_int, required=True, help='secondary path taps')
    p.add_argument('--primary', nargs='+', required=True, metavar='SRC',
                   help='one source per reference signal')
    p.add_argument('--secondary', nargs='+', required=True, metavar='SRC',
                   help='one source per control speaker, in speaker order (one per error mic)')
    p.add_argument('--mics', type=mic_list, default=None, metavar='I,J,..',
                   help='error mic channels, 0-based, comma separated (default: all)')
    p.add_argument('--source-fs', type=finite_float, default=None, metavar='HZ',
                   help='rate of the .npy and .mat sources (WAV, FLAC and SOFA carry theirs)')
    p.add_argument('--layout', choices=('taps,mics', 'mics,taps'), default=None, metavar='AXES',
                   help='axes of 2-D .npy/.mat arrays, taps,mics or mics,taps (default: the '
                        'longer axis is the taps)')
    p.add_argument('--trim-common-delay', action='store_true',
                   help='remove the smallest onset over all paths from every path')
    p.add_argument('--name', default=None, help='set name (default: the --out file stem)')
    p.add_argument('--licence', default=None, help='licence of the measurements')
    p.add_argument('--source', default=None, help='where the measurements come from')
    p.set_defaults(func=cmd_import)
    return p


def cmd_import(a) -> int:
    from . import importer, paths

    cfg = importer.ImportConfig(fs=a.fs, Lp=a.Lp, Ls=a.Ls, mics=a.mics, source_fs=a.source_fs,
                                layout=a.layout, trim_common_delay=a.trim_common_delay,
                                name=a.name, licence=a.licence, source=a.source)
    rep = importer.import_to_file(a.out, a.primary, a.secondary, cfg)
    print(f'wrote {a.out} (trim {rep.trim} samples)')
    for line in rep.path_lines():
        print(f'  {line}')
    for w in rep.warnings:
        print(f'anc: warning: {w}', file=sys.stderr)
    print(paths.describe(rep.paths))
    return 0
