"""DecNet checkpoints: ``decnet.safetensors`` (weights) + ``decnet.json`` (config, the path
set's hash, the training curve, and ``tensors_sha256``: a SHA-256 over every tensor's name,
dtype, shape and bytes). Never a pickle. Loading needs no torch; it verifies the hash (a
checkpoint written before the hash existed loads with a warning) and the config's ranges
(fs equal to the set's, tau below its primary delay, a finite scale > 0, sizes in range)."""

from __future__ import annotations

import hashlib
import json
import math
import pathlib
import shutil
import sys
import tempfile

import numpy as np
from safetensors.numpy import load_file, save_file

from ..cache import cache_dir, holds_model  # noqa: F401  (cache_dir re-exported)
from ..paths import PathSet
from .infer import DecNetInference

WEIGHTS = 'decnet.safetensors'
META = 'decnet.json'
TENSORS = ('W1', 'b1', 'W2', 'b2')


_WARNED: set[str] = set()


class CheckpointError(ValueError):
    """A missing, corrupt or mismatched DecNet checkpoint."""


def tensors_digest(tensors: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for k in sorted(tensors):
        a = np.ascontiguousarray(tensors[k])
        h.update(f'{k}|{a.dtype.str}|{a.shape}|'.encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _amend_cached(mf: pathlib.Path, key: str, value) -> bool:
    """Add ``key`` to the JSON ``mf`` of a model in our own first-use cache that was written
    without it (atomically); any other checkpoint is left as it is."""
    try:
        if mf.parent.resolve().parent != cache_dir().resolve():
            return False
        meta = json.loads(mf.read_text())
        if meta.get(key):
            return False
        tmp = mf.with_name(f'.{mf.name}.{key}.tmp')
        tmp.write_text(json.dumps({**meta, key: value}, indent=1))
        tmp.replace(mf)
        return True
    except (OSError, ValueError):
        return False


def _adopt(mf: pathlib.Path, tensors) -> bool:
    """A cached model written before checkpoints were hashed: record the hash of its
    weights as they are now (from then on they are verified)."""
    return _amend_cached(mf, 'tensors_sha256', tensors_digest(tensors))


def adopt_plant(model_dir, plant: dict) -> bool:
    """Record the measured decoupled plant in a cached checkpoint written before decnet.json
    carried it (then the next build reads its band instead of measuring)."""
    return _amend_cached(pathlib.Path(model_dir) / META, 'decoupled_plant', plant)


def check_config(config, ps: PathSet | None, where: str):
    """The ranges of a DecNet config (and, with ``ps``, its fit to the set)."""
    if not isinstance(config, dict):
        raise CheckpointError(f'{where}: config must be a JSON object')
    bounds = {'K': (1, 64), 'D': (1, 4096), 'H': (1, 65536), 'tau': (0, 4096),
              'fs': (1, 384000)}
    for k, (lo, hi) in bounds.items():
        v = config.get(k)
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise CheckpointError(f'{where}: config {k} must be an integer in {lo}..{hi}, '
                                  f'got {v!r}')
    sc = config.get('scale')
    if isinstance(sc, bool) or not isinstance(sc, (int, float)) or not math.isfinite(sc) \
            or sc <= 0:
        raise CheckpointError(f'{where}: config scale must be a finite number > 0, got '
                              f'{sc!r}')
    if ps is not None:
        if config['fs'] != ps.fs:
            raise CheckpointError(f'{where}: trained at fs {config["fs"]} Hz, the path set '
                                  f'{ps.name!r} is at {ps.fs} Hz')
        if config['K'] != ps.K:
            raise CheckpointError(f'{where}: DecNet has K = {config["K"]}, the path set '
                                  f'{ps.name!r} has K = {ps.K}')
        pd = int(ps.direct_delays()['primary'].min())
        if config['tau'] >= pd:
            raise CheckpointError(f'{where}: tau {config["tau"]} must be below the primary '
                                  f'direct-path delay ({pd} samples) of {ps.name!r}')


def cached(d: pathlib.Path, name: str, build, announce: str = '') -> pathlib.Path:
    """The model directory ``d`` of the first-use cache: returned as it is when it holds
    ``name`` (weights and JSON); otherwise ``build(tmp)`` writes it into a temporary
    directory beside it, which is renamed into place (if another process got there first,
    its model is kept)."""
    d = pathlib.Path(d)
    if holds_model(d, name):
        return d
    d.parent.mkdir(parents=True, exist_ok=True)
    if announce:
        print(f'{announce} (first use; cached in {d})')
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f'.{name}-', dir=d.parent))
    build(tmp)
    try:
        tmp.rename(d)
    except OSError:  # another process won the race: keep theirs
        shutil.rmtree(tmp, ignore_errors=True)
    return d


def save(out: str | pathlib.Path, tensors: dict[str, np.ndarray], meta: dict,
         name: str = 'decnet') -> pathlib.Path:
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.ascontiguousarray(tensors[k], dtype=np.float32) for k in tensors}
    meta = {**meta, 'tensors_sha256': tensors_digest(arrays)}
    tmp_w = out / f'.{name}.safetensors.tmp'
    save_file(arrays, str(tmp_w), metadata={'format': 'anc-' + name})
    tmp_w.replace(out / f'{name}.safetensors')
    tmp_m = out / f'.{name}.json.tmp'
    tmp_m.write_text(json.dumps(meta, indent=1))
    tmp_m.replace(out / f'{name}.json')
    return out


def load_raw(model_dir: str | pathlib.Path, name: str = 'decnet'):
    d = pathlib.Path(model_dir)
    wf, mf = d / f'{name}.safetensors', d / f'{name}.json'
    if not wf.is_file() or not mf.is_file():
        raise CheckpointError(f'{d}: no {name} checkpoint ({wf.name} and {mf.name} needed)')
    try:
        meta = json.loads(mf.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f'{mf}: not valid JSON ({exc})') from None
    try:
        tensors = load_file(str(wf))
    except Exception as exc:  # safetensors raises its own error types
        raise CheckpointError(f'{wf}: not a readable safetensors file ({exc})') from None
    if not isinstance(meta, dict):
        raise CheckpointError(f'{mf}: must be a JSON object')
    want = meta.get('tensors_sha256')
    if want is None:
        adopted = _adopt(mf, tensors)
        if str(mf) not in _WARNED:  # once per file and process
            _WARNED.add(str(mf))
            print(f'anc: warning: {mf} has no tensors_sha256 (written before checkpoints '
                  f'were hashed): its weights are not verified'
                  + ('; the first-use cache now records their hash' if adopted else ''),
                  file=sys.stderr)
    elif tensors_digest(tensors) != want:
        raise CheckpointError(f'{wf}: the weights do not match the SHA-256 in {mf.name} '
                              f'(corrupt or edited file); retrain or restore it')
    return tensors, meta


def check_paths(meta: dict, ps: PathSet | None, allow_mismatch: bool, where: str):
    if ps is None:
        return
    want = meta.get('paths_sha256')
    # A DecNet trained over several sets (robust training) serves each of them.
    shas = {want} | {t.get('sha256') for t in meta.get('trained_on', [])
                     if isinstance(t, dict)}
    if ps.digest() not in shas and not allow_mismatch:
        names = [t.get('name') for t in meta.get('trained_on', []) if isinstance(t, dict)]
        raise CheckpointError(
            f'{where}: trained for path set {meta.get("paths_name")!r} '
            f'(sha256 {str(want)[:12]}' + (f'; and {len(names) - 1} more' if len(names) > 1
                                           else '') +
            f'), not for {ps.name!r} (sha256 {ps.digest()[:12]}); '
            f'retrain, or allow the mismatch explicitly')


def load(model_dir: str | pathlib.Path, ps: PathSet | None = None,
         allow_mismatch: bool = False) -> DecNetInference:
    """Rebuild a DecNet for inference; refuses a checkpoint of another path set."""
    tensors, meta = load_raw(model_dir)
    missing = [k for k in TENSORS if k not in tensors]
    if missing:
        raise CheckpointError(f'{model_dir}: checkpoint lacks tensors {missing}')
    check_paths(meta, ps, allow_mismatch, str(model_dir))
    check_config(meta.get('config'), ps, str(model_dir))
    try:
        net = DecNetInference(tensors, meta['config'])
        net.meta = meta
        return net
    except (KeyError, ValueError) as exc:
        raise CheckpointError(f'{model_dir}: inconsistent checkpoint ({exc})') from None
