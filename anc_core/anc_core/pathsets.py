"""The built-in path sets and the names a session gives a set by (the registry above
:mod:`anc_core.paths`, the format, and :mod:`anc_core.cabin`, the car cabin).

Built-in sets (see :func:`builtin`): ``room`` (the paper's 2.80 x 2.30 x 2.10 m room,
RT60 0.35 s, simulated with pyroomacoustics), ``freefield`` (pure delays and 1/r gains of
the same geometry), ``room-moved`` (the room with the primary source moved), and
``room-far`` / ``room-far-moved`` (the room with the primary source in a far corner and
the reference taken upstream of it, so that the primary direct sound arrives at least 16
samples after the secondary ones); the car cabin ``cabin4`` (K = 4), ``cabin8`` (K = 8),
``cabin8-r2`` (K = 8, R = 2: engine and road noise) and ``cabin4-moved`` /
``cabin8-moved`` (see :mod:`anc_core.cabin`). :func:`resolve` turns a name, ``NAME~SEED``
or a ``.npz`` file into a validated :class:`~anc_core.paths.PathSet`.
"""

from __future__ import annotations

import os
import pathlib

import numpy as np

from . import cabin
from .paths import (
    ROOM_HPF_HZ,
    SPEED_OF_SOUND,
    PathSet,
    PathSetError,
    image_source_rirs,
    load,
)

BUILTIN_NAMES = ('room', 'freefield', 'room-moved', 'room-far', 'room-far-moved',
                 *cabin.NAMES)
# The paper's setup (Sec. IV-A).
ROOM_DIM = (2.80, 2.30, 2.10)
ROOM_RT60 = 0.35
ROOM_FS = 2000
ROOM_LP = 128
ROOM_LS = 32

# Headrest-like layout: two error microphones 0.30 m apart at head height, each with its
# own loudspeaker 0.10 m behind it, and a primary source about 1.6 m in front, so that the
# primary direct sound (about 9 samples) arrives after the secondary ones (1 to 2 samples).
MICS = ((1.90, 1.00, 1.10), (1.90, 1.30, 1.10))
SPEAKERS = ((2.00, 1.00, 1.10), (2.00, 1.30, 1.10))
PRIMARY_SOURCE = (0.40, 0.60, 1.20)
PRIMARY_SOURCE_MOVED = (0.50, 1.90, 0.90)
# room-far: the primary source in the corner farthest from the listener (about 2.1 m, 12
# samples) and the reference picked up upstream of it, REFERENCE_LEAD samples before the
# noise radiates into the room (a reference microphone 1.4 m up a duct or a structure):
# the primary direct sound then arrives after about 20 samples, at least 16 after every
# secondary one, the causality margin the paper's measured paths appear to have.
PRIMARY_SOURCE_FAR = (0.25, 2.05, 0.30)
PRIMARY_SOURCE_FAR_MOVED = (0.30, 0.25, 1.80)
REFERENCE_LEAD = 8
_SOURCES = {'room': PRIMARY_SOURCE, 'freefield': PRIMARY_SOURCE,
            'room-moved': PRIMARY_SOURCE_MOVED, 'room-far': PRIMARY_SOURCE_FAR,
            'room-far-moved': PRIMARY_SOURCE_FAR_MOVED}


def resolve(spec: str | pathlib.Path | PathSet, fs: int | None = None) -> PathSet:
    """A built-in name, ``NAME~SEED`` (the built-in set with every position jittered by
    up to 5 cm, seed SEED: another seat) or a ``.npz`` file name -> validated
    :class:`PathSet`."""
    name, tilde, seed = str(spec).partition('~')
    if isinstance(spec, PathSet):
        ps = spec
    elif str(spec) in BUILTIN_NAMES:
        ps = builtin(str(spec))
    elif tilde and name in BUILTIN_NAMES:
        if not seed.isdigit():
            raise PathSetError(f'path set {str(spec)!r}: the jitter seed after ~ must be an '
                               f'integer >= 0')
        ps = builtin(name, seed=int(seed))
        ps = PathSet(ps.primary, ps.secondary, ps.fs, dict(ps.meta, name=str(spec)))
    elif str(spec).endswith('.npz') or pathlib.Path(spec).exists():
        ps = load(spec)
    else:
        raise PathSetError(f'unknown path set {str(spec)!r}: use one of '
                           f'{", ".join(BUILTIN_NAMES)} (NAME~SEED: jittered) or a .npz file')
    if fs is not None and int(fs) != ps.fs:
        raise PathSetError(f'fs mismatch: path set {ps.name!r} is {ps.fs} Hz, '
                           f'expected {int(fs)} Hz')
    return ps


_CACHE: dict[tuple, PathSet] = {}
# Bump when the construction of a built-in set changes: the disk cache is keyed by it.
BUILD_VERSION = 2


def builtin(name: str, seed: int | None = None) -> PathSet:
    """The built-in set ``name`` (``seed`` jitters positions by 5 cm): built once per
    machine with pyroomacoustics and kept in the cache directory (a process that only needs
    the arrays then never imports pyroomacoustics: 250 MB and a second less per node), and
    once per process in memory. The cached file is the built set itself (same SHA-256)."""
    if name not in BUILTIN_NAMES:
        raise PathSetError(f'unknown built-in path set {name!r}: use one of '
                           f'{", ".join(BUILTIN_NAMES)}')
    key = (name, seed)
    if key in _CACHE:
        return _CACHE[key]
    from .cache import cache_dir
    f = cache_dir() / 'paths' / f'{name}-{seed}-v{BUILD_VERSION}-{_builder_version()}.npz'
    if f.is_file():
        try:
            ps = load(f)
            _CACHE[key] = PathSet(ps.primary, ps.secondary, ps.fs,
                                  dict(ps.meta, name=name, seed=seed))
            return _CACHE[key]
        except PathSetError:
            pass  # a damaged cache entry: build again
    _CACHE[key] = _build(name, seed)
    try:  # atomically: a concurrent reader never sees half a file
        f.parent.mkdir(parents=True, exist_ok=True)
        tmp = f.with_name(f'.{f.name}.{os.getpid()}.tmp')
        _CACHE[key].save(tmp)
        os.replace(tmp, f)
    except OSError:
        pass  # a read-only cache: build each time
    return _CACHE[key]


def _build(name: str, seed: int | None) -> PathSet:
    if name in cabin.NAMES:
        return cabin.build(name, seed)
    mics, spk, src = np.array(MICS), np.array(SPEAKERS), np.array(_SOURCES[name])
    if seed is not None:
        rng = np.random.default_rng(seed)
        mics = mics + rng.uniform(-0.05, 0.05, mics.shape)
        spk = spk + rng.uniform(-0.05, 0.05, spk.shape)
        src = src + rng.uniform(-0.05, 0.05, src.shape)
    if name == 'freefield':
        ps = _freefield(mics, spk, src)
    else:
        ps = _room(mics, spk, src, lead=REFERENCE_LEAD if name.startswith('room-far') else 0)
    return PathSet(ps.primary, ps.secondary, ps.fs, dict(ps.meta, name=name, seed=seed))


def _builder_version() -> str:
    """The version of pyroomacoustics the sets are built with, without importing it."""
    import importlib.metadata
    try:
        return 'pra' + importlib.metadata.version('pyroomacoustics')
    except importlib.metadata.PackageNotFoundError:
        return 'pra-none'


def _geometry_meta(mics, spk, src) -> dict:
    return {'mics': np.round(mics, 4).tolist(), 'speakers': np.round(spk, 4).tolist(),
            'primary_source': np.round(src, 4).tolist(), 'room_dim': list(ROOM_DIM)}


def _freefield(mics, spk, src) -> PathSet:
    """Pure integer delays with 1/(4 pi r) gains: the ideal free field of the same layout."""
    fs, K = ROOM_FS, len(mics)
    prim = np.zeros((K, 1, ROOM_LP))
    sec = np.zeros((K, K, ROOM_LS))
    for k in range(K):
        r = np.linalg.norm(mics[k] - src)
        prim[k, 0, int(round(r / SPEED_OF_SOUND * fs))] = 1.0 / (4 * np.pi * r)
        for l in range(K):
            r = np.linalg.norm(mics[k] - spk[l])
            sec[k, l, int(round(r / SPEED_OF_SOUND * fs))] = 1.0 / (4 * np.pi * r)
    meta = {'source': 'anc_core.paths free field', 'kind': 'simulated',
            'model': 'integer-sample pure delays, 1/(4 pi r) gains', 'licence': 'CC0-1.0',
            **_geometry_meta(mics, spk, src)}
    return PathSet(prim, sec, fs, meta)


def _room(mics, spk, src, lead: int = 0) -> PathSet:
    """Image-source room of the paper (responses from :func:`image_source_rirs`), cut to
    ROOM_LP / ROOM_LS. All paths are then scaled by one common gain so that the mean
    energy of the s_kk is 1 (the optimal controller is unchanged).
    ``lead`` delays the primary paths by that many samples (a reference taken upstream).
    """
    fs, K = ROOM_FS, len(mics)
    rirs, info = image_source_rirs(ROOM_DIM, ROOM_RT60, fs, [src, *spk], mics)

    def cut(h, n):
        h = h[:n]
        return np.pad(h, (0, n - len(h)))

    prim = np.stack([np.pad(cut(rirs[k][0], ROOM_LP - lead), (lead, 0))[None, :]
                     for k in range(K)])
    sec = np.stack([np.stack([cut(rirs[k][1 + l], ROOM_LS) for l in range(K)])
                    for k in range(K)])
    gain = 1.0 / np.sqrt(np.mean(np.sum(sec[np.arange(K), np.arange(K)] ** 2, axis=-1)))
    prim, sec = prim * gain, sec * gain
    meta = {'source': f'pyroomacoustics {info["version"]} image-source model',
            'kind': 'simulated', 'rt60_s': ROOM_RT60, 'max_order': info['max_order'],
            'absorption': info['absorption'], 'fractional_delay_offset_removed': info['offset'],
            'highpass': f'causal butterworth order 2 at {ROOM_HPF_HZ} Hz',
            'common_gain': float(gain), 'licence': 'CC0-1.0', **_geometry_meta(mics, spk, src)}
    if lead:
        meta['reference_lead_samples'] = int(lead)
    return PathSet(prim, sec, fs, meta)
