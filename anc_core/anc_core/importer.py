"""Measured impulse responses -> a validated :class:`~anc_core.paths.PathSet` (``anc paths
import``).

One *source* is one reference signal's loudspeaker or one control speaker, and holds that
source's impulse responses to every microphone:

  ``FILE.wav``, ``FILE.flac``  one channel per mic at the file's own rate (soundfile; float or
                               integer PCM, which reads as full scale 1.0)
  ``FILE.npy``                 a 1-D (one mic) or 2-D array; the rate is ``source_fs``
  ``FILE.mat:VARIABLE``        a MATLAB variable: v4 to v7 through scipy.io, v7.3 (HDF5)
                               through h5py; the rate is ``source_fs``
  ``FILE.sofa:INDEX``          a SOFA file of DataType FIR or FIR-E (GeneralFIR, GeneralFIR-E,
                               SingleRoomMIMOSRIR, SingleRoomSRIR, ...): the receivers R of
                               Data.IR are the mics, the rate is Data.SamplingRate, and an
                               integer Data.Delay is applied as leading zeros

SOFA INDEX rule. Data.IR of shape (M, R, N) (FIR): INDEX = m selects measurement m. Data.IR of
shape (M, R, N, E) (FIR-E): INDEX = e selects emitter e of measurement 0 when M == 1, and
INDEX = ``m,e`` selects measurement m, emitter e (required when M > 1, so that a file with
several measurements is never read at a silently chosen one).

2-D arrays (.npy, .mat): the tap axis is the longer one unless ``layout`` says otherwise
(``'taps,mics'``: shape (taps, mics); ``'mics,taps'``: shape (mics, taps)); a square array
needs ``layout``. h5py sees a MATLAB v7.3 array transposed: it is transposed back, so that
``layout`` names the shape MATLAB shows, for v5 and v7.3 alike. WAV, FLAC and SOFA carry their
own layout and ignore ``layout``.

What an import does, in this order (:func:`import_paths`):
  1. read every source, pick the error mics (``mics``, default all): K mics, K secondary
     sources (speaker l is the l-th one), R primary sources;
  2. resample each source to ``fs`` with ``scipy.signal.resample_poly`` (up/down: the reduced
     fraction of the two integer rates), times source rate / fs: resample_poly resamples a
     *signal*, while a filter's taps are T * h(t), so without that gain the in-band response
     would scale by fs / source rate. A unit delta stays a unit delta at the same time (40
     samples at 8 kHz -> 10 samples at 2 kHz), and the magnitude response below the new
     Nyquist is kept (tests/core/test_import.py checks both);
  3. with ``trim_common_delay``, remove the same number of leading samples from every path,
     primary and secondary alike: the smallest direct-sound onset over all paths. Delays are
     physics: paths are never aligned one by one, every relative delay is kept;
  4. truncate to Lp / Ls taps (zero-pad shorter ones) and report, per path, the fraction of
     its resampled energy that the trim and truncation keep, with a warning under 90 %;
  5. build the PathSet (meta: name, kind 'measured', source, licence, every source with its
     format, rate and length, the error mics, the resampling, the energy kept, the trim, the
     importer version) and refuse an acausal one: the earliest primary direct sound must come
     after the latest secondary one (``PathSet.direct_delays``, the rule of ``describe``).

Every rejection is an :class:`ImporterError` (a :class:`~anc_core.paths.PathSetError`) that
names the file and what is wrong. soundfile, scipy.io, h5py and sofar are imported only when a
source of their format is read.

Usage::

    from anc_core import importer
    cfg = importer.ImportConfig(fs=2000, Lp=128, Ls=32, mics=(0, 2))
    rep = importer.import_to_file('measured.npz', ['ref.wav'], ['spk1.wav', 'spk2.wav'], cfg)
    print('\\n'.join(rep.path_lines() + list(rep.warnings)))
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import warnings
from collections.abc import Sequence

import numpy as np
from scipy import signal

from . import paths

IMPORTER_VERSION = 1
FORMATS = ('.wav', '.flac', '.npy', '.mat', '.sofa')
LAYOUTS = ('taps,mics', 'mics,taps')
MAX_UPSAMPLING = 64
ENERGY_WARN = 0.90
SOURCE_SYNTAX = 'FILE.wav, FILE.flac, FILE.npy, FILE.mat:VARIABLE or FILE.sofa:INDEX'


class ImporterError(paths.PathSetError):
    """A source that cannot be imported, or an import that would give a bad path set."""


@dataclasses.dataclass(frozen=True)
class SourceSpec:
    """One ``SRC`` as given: ``path``, format (``'.wav'`` ...) and ``key`` (after ``:``)."""

    spec: str
    path: pathlib.Path
    fmt: str
    key: str | None = None


@dataclasses.dataclass(frozen=True)
class Response:
    """One source's impulse responses to every mic, as read: ``h`` (mics, taps) at ``fs``."""

    spec: SourceSpec
    h: np.ndarray  # (C, N) float64
    fs: int
    info: dict


@dataclasses.dataclass(frozen=True)
class ImportConfig:
    """What to build: rate ``fs``, lengths ``Lp``/``Ls``, error ``mics`` (None: all) ..."""

    fs: int
    Lp: int
    Ls: int
    mics: tuple[int, ...] | None = None
    source_fs: float | None = None
    layout: str | None = None
    trim_common_delay: bool = False
    name: str | None = None
    licence: str | None = None
    source: str | None = None

    def __post_init__(self):
        for what in ('fs', 'Lp', 'Ls'):
            v = getattr(self, what)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise ImporterError(f'{what} must be a positive integer, got {v!r}')
        if self.mics is not None:
            mics = tuple(self.mics)
            if not mics:
                raise ImporterError('mics must name at least one channel')
            for m in mics:
                if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 0:
                    raise ImporterError(f'mics must be channel indices >= 0, got {m!r}')
            if len(set(mics)) != len(mics):
                raise ImporterError(f'mics must not repeat a channel, got {list(mics)}')
            object.__setattr__(self, 'mics', tuple(int(m) for m in mics))
        if self.source_fs is not None:
            object.__setattr__(self, 'source_fs', _rate(self.source_fs, '--source-fs'))
        if self.layout is not None and self.layout not in LAYOUTS:
            raise ImporterError(f'layout must be one of {", ".join(LAYOUTS)}, '
                                f'got {self.layout!r}')


@dataclasses.dataclass(frozen=True)
class ImportReport:
    """The imported set, the energy each path keeps, the trim and the warnings."""

    paths: paths.PathSet
    energy_kept: dict[str, np.ndarray]  # 'primary' (K, R), 'secondary' (K, K)
    trim: int
    warnings: tuple[str, ...]
    labels: dict[str, list]  # the same shapes: a readable name of every path

    def path_lines(self) -> list[str]:
        """One line per path: its name, direct-sound onset and the energy it keeps."""
        dl = self.paths.direct_delays()
        out = []
        for kind in ('primary', 'secondary'):
            e = self.energy_kept[kind]
            for idx in np.ndindex(e.shape):
                lab = self.labels[kind][idx[0]][idx[1]]
                out.append(f'{kind:<9} {lab}: onset {int(dl[kind][idx])} samples, '
                           f'energy kept {100 * e[idx]:.1f} %')
        return out


def _rate(v, what: str) -> int:
    """A sampling rate -> int Hz; it must be positive, finite and whole (resample_poly)."""
    try:
        f = float(np.asarray(v, dtype=np.float64).reshape(-1)[0]) if np.size(v) == 1 else None
    except (TypeError, ValueError):
        f = None
    if f is None or not math.isfinite(f) or f <= 0:
        raise ImporterError(f'{what}: the sampling rate must be a positive finite number of '
                            f'Hz, got {v!r}')
    if f != round(f):
        raise ImporterError(f'{what}: the sampling rate must be a whole number of Hz '
                            f'(resampling uses integer ratios), got {f:g}')
    return int(round(f))


def parse_source(spec: str) -> SourceSpec:
    """``FILE.ext`` or ``FILE.mat:VARIABLE`` / ``FILE.sofa:INDEX`` -> :class:`SourceSpec`."""
    spec = str(spec)
    path_txt, key = spec, None
    if ':' in spec:
        head, tail = spec.rsplit(':', 1)
        suffix = pathlib.Path(head).suffix.lower()
        if suffix in ('.mat', '.sofa'):
            path_txt, key = head, tail
        elif suffix in FORMATS:
            raise ImporterError(f'{spec}: a {suffix} source takes no ":{tail}" (only '
                                f'.mat:VARIABLE and .sofa:INDEX do)')
    path = pathlib.Path(path_txt)
    fmt = path.suffix.lower()
    if fmt not in FORMATS:
        raise ImporterError(f'{spec}: unknown format {fmt or "(no extension)"!r}: a source is '
                            f'{SOURCE_SYNTAX}')
    if fmt in ('.mat', '.sofa') and not key:
        what = 'VARIABLE' if fmt == '.mat' else 'INDEX'
        raise ImporterError(f'{spec}: missing :{what} (write {path}:{what})')
    return SourceSpec(spec, path, fmt, key)


def read_source(src: str | SourceSpec, source_fs: float | None = None,
                layout: str | None = None) -> Response:
    """Read one source: its impulse responses (mics, taps), rate and provenance."""
    src = src if isinstance(src, SourceSpec) else parse_source(src)
    path = src.path
    if not path.is_file():
        raise ImporterError(f'{src.spec}: file not found'
                            + (' (it is a directory)' if path.is_dir() else ''))
    if path.stat().st_size == 0:
        raise ImporterError(f'{src.spec}: empty file (0 bytes)')
    if src.fmt in ('.wav', '.flac'):
        h, fs, info = _read_audio(src)
    elif src.fmt == '.npy':
        h, fs, info = _read_npy(src, layout)
    elif src.fmt == '.mat':
        h, fs, info = _read_mat(src, layout)
    else:
        h, fs, info = _read_sofa(src)
    if fs is None:
        if source_fs is None:
            raise ImporterError(f'{src.spec}: a {src.fmt} source carries no sampling rate: give '
                                f'it with --source-fs')
        fs = _rate(source_fs, '--source-fs')
        info['fs_from'] = 'source_fs'
    else:
        fs = _rate(fs, src.spec)
        info['fs_from'] = 'file'
        if source_fs is not None and _rate(source_fs, '--source-fs') != fs:
            raise ImporterError(f'{src.spec}: --source-fs {_rate(source_fs, "--source-fs")} Hz '
                                f'conflicts with the file\'s own rate {fs} Hz (--source-fs is '
                                f'for .npy and .mat sources)')
    info.update(spec=src.spec, fs=fs, length=int(h.shape[1]), channels=int(h.shape[0]))
    return Response(src, h, fs, info)


def _checked(a, src: SourceSpec, layout: str | None, explicit: bool = False) -> np.ndarray:
    """A read array -> finite float64 (mics, taps); ``explicit``: already (mics, taps)."""
    if not isinstance(a, np.ndarray):
        raise ImporterError(f'{src.spec}: not a numeric array ({type(a).__name__})')
    if a.dtype.kind == 'c':
        raise ImporterError(f'{src.spec}: complex values: impulse responses must be real')
    if a.dtype.kind not in 'iuf':
        raise ImporterError(f'{src.spec}: not a numeric array (dtype {a.dtype})')
    if a.ndim == 0 or a.ndim > 2:
        raise ImporterError(f'{src.spec}: impulse responses must be a 1-D or 2-D array, got '
                            f'shape {a.shape}')
    if a.size == 0:
        raise ImporterError(f'{src.spec}: zero-length responses (shape {a.shape})')
    a = np.asarray(a, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        bad = int(a.size - np.count_nonzero(np.isfinite(a)))
        raise ImporterError(f'{src.spec}: {bad} non-finite values (NaN or Inf)')
    if a.ndim == 1:
        return a[None, :]
    if explicit or layout == 'mics,taps':
        return a
    if layout == 'taps,mics':
        return a.T
    if a.shape[0] == a.shape[1]:
        raise ImporterError(f'{src.spec}: square array {a.shape}: say which axis holds the taps '
                            f'with --layout taps,mics or mics,taps')
    return a.T if a.shape[0] > a.shape[1] else a


def _read_audio(src: SourceSpec):
    import soundfile

    try:
        with soundfile.SoundFile(str(src.path)) as f:
            subtype = f.subtype
            data = f.read(dtype='float64', always_2d=True)  # (frames, channels)
            fs = f.samplerate
    except Exception as exc:  # soundfile.LibsndfileError, RuntimeError ...
        raise ImporterError(f'{src.spec}: not a readable {src.fmt[1:].upper()} file '
                            f'({exc})') from None
    h = _checked(data.T, src, None, explicit=True)
    return h, fs, {'format': src.fmt[1:], 'subtype': subtype}


def _read_npy(src: SourceSpec, layout):
    try:
        a = np.load(src.path, allow_pickle=False)
    except Exception as exc:  # ValueError (pickled / object arrays), EOFError, OSError
        raise ImporterError(f'{src.spec}: not a readable .npy array ({exc})') from None
    if not isinstance(a, np.ndarray):
        a.close()
        raise ImporterError(f'{src.spec}: an .npz archive, not a .npy array')
    return _checked(a, src, layout), None, {'format': 'npy', 'shape': list(a.shape)}


def _read_mat(src: SourceSpec, layout):
    import h5py

    if h5py.is_hdf5(src.path):
        return _read_mat73(src, layout)
    import scipy.io

    try:
        names = [n for n, _, _ in scipy.io.whosmat(src.path)]
        if src.key not in names:
            raise ImporterError(f'{src.spec}: no variable {src.key!r} (the file has '
                                f'{", ".join(names) or "no variables"})')
        a = scipy.io.loadmat(src.path, variable_names=[src.key])[src.key]
    except ImporterError:
        raise
    except NotImplementedError:  # a v7.3 file h5py did not recognize
        raise ImporterError(f'{src.spec}: a MATLAB v7.3 file that is not readable HDF5') \
            from None
    except Exception as exc:  # scipy.io.matlab.MatReadError, ValueError ...
        raise ImporterError(f'{src.spec}: not a readable .mat file ({exc})') from None
    if not isinstance(a, np.ndarray):  # sparse
        raise ImporterError(f'{src.spec}: variable {src.key!r} is not a dense numeric array '
                            f'({type(a).__name__})')
    return _checked(a, src, layout), None, {'format': 'mat', 'version': 'v4-v7',
                                            'shape': list(a.shape)}


def _read_mat73(src: SourceSpec, layout):
    import h5py

    try:
        with h5py.File(src.path, 'r') as f:
            names = [n for n in f.keys() if not n.startswith('#')]
            if src.key not in names:
                raise ImporterError(f'{src.spec}: no variable {src.key!r} (the file has '
                                    f'{", ".join(names) or "no variables"})')
            node = f[src.key]
            cls = node.attrs.get('MATLAB_class', b'')
            cls = cls.decode() if isinstance(cls, bytes) else str(cls)
            if not isinstance(node, h5py.Dataset) or cls in ('char', 'logical', 'cell',
                                                               'struct', 'function_handle'):
                raise ImporterError(f'{src.spec}: variable {src.key!r} is not a numeric array '
                                    f'(MATLAB class {cls or type(node).__name__})')
            if node.attrs.get('MATLAB_empty', 0):
                raise ImporterError(f'{src.spec}: zero-length responses (empty variable)')
            if node.dtype.names and {'real', 'imag'} <= set(node.dtype.names):
                raise ImporterError(f'{src.spec}: complex values: impulse responses must be '
                                    f'real')
            a = node[()]
    except ImporterError:
        raise
    except Exception as exc:  # OSError, KeyError ...
        raise ImporterError(f'{src.spec}: not a readable MATLAB v7.3 file ({exc})') from None
    a = np.asarray(a).T  # h5py sees MATLAB's column-major array transposed
    return _checked(a, src, layout), None, {'format': 'mat', 'version': 'v7.3',
                                            'shape': list(a.shape)}


def _sofa_index(src: SourceSpec, M: int, E: int | None) -> tuple[int, int | None]:
    parts = src.key.split(',')
    try:
        idx = [int(p) for p in parts]
    except ValueError:
        what = 'an integer' + (' or M,E' if E is not None else '')
        raise ImporterError(f'{src.spec}: INDEX must be {what}, got {src.key!r}') from None
    if E is None:
        if len(idx) != 1:
            raise ImporterError(f'{src.spec}: Data.IR is (M, R, N): INDEX is one measurement '
                                f'index, got {src.key!r}')
        m, e = idx[0], None
    elif len(idx) == 2:
        m, e = idx
    elif len(idx) == 1 and M == 1:
        m, e = 0, idx[0]
    elif len(idx) == 1:
        raise ImporterError(f'{src.spec}: Data.IR has M = {M} measurements of E = {E} '
                            f'emitters: write {src.path}:M,E')
    else:
        raise ImporterError(f'{src.spec}: INDEX is E or M,E, got {src.key!r}')
    if not 0 <= m < M:
        raise ImporterError(f'{src.spec}: measurement index {m} out of range: Data.IR has '
                            f'M = {M} measurements (0..{M - 1})')
    if e is not None and not 0 <= e < E:
        raise ImporterError(f'{src.spec}: emitter index {e} out of range: Data.IR has '
                            f'E = {E} emitters (0..{E - 1})')
    return m, e


def _read_sofa(src: SourceSpec):
    import sofar

    try:
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')  # deprecated / preliminary conventions
            sofa = sofar.read_sofa(str(src.path), verify=False, verbose=False)
        dtype = str(getattr(sofa, 'GLOBAL_DataType', ''))
        convention = str(getattr(sofa, 'GLOBAL_SOFAConventions', ''))
        ir = np.asarray(sofa.Data_IR) if dtype in ('FIR', 'FIR-E') else None
        rate = np.asarray(sofa.Data_SamplingRate, dtype=np.float64)
        delay = np.asarray(getattr(sofa, 'Data_Delay', 0), dtype=np.float64)
    except Exception as exc:  # OSError (not netCDF), AttributeError, ValueError ...
        raise ImporterError(f'{src.spec}: not a readable SOFA file ({exc})') from None
    if ir is None:
        raise ImporterError(f'{src.spec}: SOFA DataType {dtype!r} ({convention}) holds no '
                            f'impulse responses: FIR or FIR-E is needed')
    want = 3 if dtype == 'FIR' else 4
    if ir.ndim != want:
        raise ImporterError(f'{src.spec}: Data.IR of DataType {dtype} must be '
                            f'{"(M, R, N)" if want == 3 else "(M, R, N, E)"}, got {ir.shape}')
    M = ir.shape[0]
    m, e = _sofa_index(src, M, ir.shape[3] if want == 4 else None)
    h = ir[m] if e is None else ir[m, :, :, e]  # (R, N)
    rate = rate.reshape(-1)  # (I,) or (M,)
    if rate.size == 0:
        raise ImporterError(f'{src.spec}: Data.SamplingRate is empty')
    fs = rate[m] if rate.size == M else rate[0]
    h = _checked(np.asarray(h), src, None, explicit=True)
    d = _sofa_delay(delay, src, m, e, h.shape[0])
    if np.any(d):
        n = h.shape[1] + int(d.max())
        h = np.stack([np.pad(row, (di, n - len(row) - di))
                      for row, di in zip(h, d.tolist(), strict=True)])
    info = {'format': 'sofa', 'convention': convention, 'measurement': m,
            'delay_applied': [int(v) for v in d]}
    if e is not None:
        info['emitter'] = e
    return h, float(fs), info


def _sofa_delay(delay: np.ndarray, src: SourceSpec, m: int, e: int | None, R: int):
    """Data.Delay ((I|M, R) or (I|M, R, I|E)) of the chosen IRs -> integer samples (R,)."""
    if delay.size <= 1:
        d = np.full(R, float(delay.reshape(-1)[0]) if delay.size else 0.0)
    elif delay.ndim in (2, 3) and delay.shape[1] in (1, R):
        d = delay[min(m, delay.shape[0] - 1)]
        if delay.ndim == 3:
            d = d[:, min(e or 0, delay.shape[2] - 1)]
        d = np.broadcast_to(d, (R,))
    else:
        raise ImporterError(f'{src.spec}: Data.Delay of shape {delay.shape} does not match '
                            f'Data.IR')
    if not np.all(np.isfinite(d)) or np.any(d < 0) or np.any(d != np.round(d)):
        raise ImporterError(f'{src.spec}: Data.Delay {d.tolist()} is not a whole number of '
                            f'samples >= 0 (fractional delays are not applied)')
    return np.round(d).astype(int)


def resample(h: np.ndarray, fs_from: int, fs_to: int) -> np.ndarray:
    """Impulse responses (..., N) at ``fs_from`` -> at ``fs_to``, same in-band response.

    Anti-aliased polyphase resampling (``scipy.signal.resample_poly``, the reduced fraction
    of the rates) times fs_from / fs_to: a filter's taps are T * h(t), not samples of h(t).
    """
    g = math.gcd(int(fs_from), int(fs_to))
    up, down = int(fs_to) // g, int(fs_from) // g
    if up == down:
        return np.array(h, dtype=np.float64)
    return signal.resample_poly(h, up, down, axis=-1) * (fs_from / fs_to)


def _pick(r: Response, mics: Sequence[int], asked: bool, first: Response) -> np.ndarray:
    """The error mics of one source, after the channel-count checks."""
    C, C0 = r.h.shape[0], first.h.shape[0]
    if asked and max(mics) >= C:
        raise ImporterError(f'{r.spec.spec}: has {C} mic channel{"s" * (C != 1)} '
                            f'(0..{C - 1}) but --mics asks for channel {max(mics)}')
    if C != C0:
        raise ImporterError(f'{r.spec.spec}: has {C} mic channels but {first.spec.spec} has '
                            f'{C0}: every source must hold the same microphones')
    h = r.h[list(mics)]
    for c, row in zip(mics, h, strict=True):
        if not np.any(row):
            raise ImporterError(f'{r.spec.spec}: the response to mic channel {c} is all zero')
    return h


def import_paths(primary: Sequence[str], secondary: Sequence[str],
                 cfg: ImportConfig) -> ImportReport:
    """Read, resample, trim and truncate the sources into a validated path set.

    ``primary``: one source per reference signal (R); ``secondary``: one source per control
    speaker, in speaker order (K, the number of error mics).
    """
    if not primary or not secondary:
        raise ImporterError('at least one primary and one secondary source are needed')
    if cfg.mics is not None and len(secondary) != len(cfg.mics):
        raise ImporterError(f'{len(secondary)} secondary source(s) for K = {len(cfg.mics)} '
                            f'error mics (--mics {",".join(map(str, cfg.mics))}): one speaker '
                            f'per error mic is needed')
    specs = [parse_source(s) for s in (*primary, *secondary)]
    first = read_source(specs[0], cfg.source_fs, cfg.layout)
    C = first.h.shape[0]
    mics = cfg.mics if cfg.mics is not None else tuple(range(C))
    K, R = len(mics), len(primary)
    if len(secondary) != K:
        raise ImporterError(f'{len(secondary)} secondary source(s) for K = {K} error mics '
                            f'(every channel of {first.spec.spec}; choose them with --mics): '
                            f'one speaker per error mic is needed')
    resp = [first] + [read_source(s, cfg.source_fs, cfg.layout) for s in specs[1:]]
    picked = []
    for r in resp:
        h = _pick(r, mics, cfg.mics is not None, first)
        if cfg.fs / r.fs > MAX_UPSAMPLING:
            raise ImporterError(f'{r.spec.spec}: upsampling {r.fs} Hz -> {cfg.fs} Hz is a ratio '
                                f'of {cfg.fs / r.fs:g}, above {MAX_UPSAMPLING}')
        picked.append(resample(h, r.fs, cfg.fs))  # (K, N') at cfg.fs

    onsets = [paths.onset(h) for h in picked]  # (K,) each: the rule of direct_delays()
    trim = int(min(int(o.min()) for o in onsets)) if cfg.trim_common_delay else 0

    def cut(h, L):
        out = np.zeros((h.shape[0], L))
        part = h[:, trim:trim + L]
        out[:, :part.shape[1]] = part
        return out, np.sum(out ** 2, axis=-1) / np.sum(h ** 2, axis=-1)

    prim = np.zeros((K, R, cfg.Lp))
    sec = np.zeros((K, K, cfg.Ls))
    kept = {'primary': np.zeros((K, R)), 'secondary': np.zeros((K, K))}
    labels = {'primary': [[f'ref {r + 1} -> mic {k + 1} [channel {mics[k]} of {primary[r]}]'
                           for r in range(R)] for k in range(K)],
              'secondary': [[f'speaker {l + 1} -> mic {k + 1} [channel {mics[k]} of '
                             f'{secondary[l]}]' for l in range(K)] for k in range(K)]}
    for i, h in enumerate(picked):
        kind, j = ('primary', i) if i < R else ('secondary', i - R)
        name = 'Lp' if kind == 'primary' else 'Ls'
        L = getattr(cfg, name)
        for k in range(K):  # the direct sound must survive the truncation
            if int(onsets[i][k]) - trim >= L:
                raise ImporterError(
                    f'{labels[kind][k][j]}: the truncation to {name} = {L} taps cuts off its '
                    f'direct sound (at {int(onsets[i][k])} samples at {cfg.fs} Hz, trim '
                    f'{trim}): raise --{name} or use --trim-common-delay')
        c, e = cut(h, L)
        if kind == 'primary':
            prim[:, j], kept['primary'][:, j] = c, e
        else:
            sec[:, j], kept['secondary'][:, j] = c, e

    warn = []
    for kind, name in (('primary', 'Lp'), ('secondary', 'Ls')):
        for idx in np.ndindex(kept[kind].shape):
            if kept[kind][idx] < ENERGY_WARN:
                warn.append(f'{labels[kind][idx[0]][idx[1]]}: trim and truncation to {name} = '
                            f'{getattr(cfg, name)} taps keep {100 * kept[kind][idx]:.1f} % of '
                            f'its energy (under {100 * ENERGY_WARN:.0f} %)')

    rates = sorted({r.fs for r in resp})
    resampling = []
    for fs_from in rates:
        g = math.gcd(fs_from, cfg.fs)
        resampling.append({'from': fs_from, 'to': cfg.fs, 'up': cfg.fs // g,
                           'down': fs_from // g, 'gain': fs_from / cfg.fs,
                           'method': 'scipy.signal.resample_poly'})
    meta = {'name': cfg.name or 'measured', 'kind': 'measured', 'source': cfg.source,
            'licence': cfg.licence,
            'sources': {'primary': [r.info for r in resp[:R]],
                        'secondary': [r.info for r in resp[R:]]},
            'error_mics': list(mics), 'resampling': resampling,
            'energy_kept': {k: np.round(v, 6).tolist() for k, v in kept.items()},
            'trim_samples': trim, 'trim_common_delay': bool(cfg.trim_common_delay),
            'importer': {'module': __name__, 'version': IMPORTER_VERSION}}
    ps = paths.PathSet(prim, sec, cfg.fs, meta)

    dl = ps.direct_delays()
    kp = np.unravel_index(np.argmin(dl['primary']), dl['primary'].shape)
    ks = np.unravel_index(np.argmax(dl['secondary']), dl['secondary'].shape)
    if int(dl['primary'][kp]) <= int(dl['secondary'][ks]):
        raise ImporterError(
            f'acausal set: the earliest primary direct sound ({labels["primary"][kp[0]][kp[1]]})'
            f' arrives at {int(dl["primary"][kp])} samples, not after the latest secondary '
            f'one ({labels["secondary"][ks[0]][ks[1]]}) at {int(dl["secondary"][ks])} samples '
            f'({cfg.fs} Hz): no causal controller can cancel it')
    return ImportReport(ps, kept, trim, tuple(warn), labels)


def import_to_file(out: str | pathlib.Path, primary: Sequence[str], secondary: Sequence[str],
                   cfg: ImportConfig) -> ImportReport:
    """:func:`import_paths`, then save to ``out`` (a new ``.npz``; its stem is the default
    name). ``out`` is checked before any source is read."""
    out = pathlib.Path(out)
    if out.exists():
        raise ImporterError(f'{out}: already exists (remove it or choose another --out)')
    if out.suffix != '.npz':
        raise ImporterError(f'{out}: a path set file must end in .npz')
    if cfg.name is None:
        cfg = dataclasses.replace(cfg, name=out.stem)
    rep = import_paths(primary, secondary, cfg)
    rep.paths.save(out)
    return rep
