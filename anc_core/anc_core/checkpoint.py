"""Checkpoints of the project's models (DecNet, Deep MANC): ``NAME.safetensors`` (weights)
+ ``NAME.json`` (config, the path set's hash, the training curve, and ``tensors_sha256``: a
SHA-256 over every tensor's name, dtype, shape and bytes). Never a pickle. Loading needs no
torch and verifies the hash (a checkpoint written before the hash existed loads with a
warning); the first-use cache builds a model once, atomically."""

from __future__ import annotations

import hashlib
import json
import pathlib
import shutil
import sys
import tempfile

import numpy as np
from safetensors.numpy import load_file, save_file

from .cache import cache_dir, holds_model
from .paths import PathSet

_WARNED: set[str] = set()


class CheckpointError(ValueError):
    """A missing, corrupt or mismatched checkpoint."""


def tensors_digest(tensors: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for k in sorted(tensors):
        a = np.ascontiguousarray(tensors[k])
        h.update(f'{k}|{a.dtype.str}|{a.shape}|'.encode())
        h.update(a.tobytes())
    return h.hexdigest()


def amend_cached(mf: pathlib.Path, key: str, value, stale=None) -> bool:
    """Add ``key`` to the JSON ``mf`` of a model in our own first-use cache that was written
    without it, or where ``stale(old value)`` says so (atomically); any other checkpoint
    is left as it is."""
    try:
        if mf.parent.resolve().parent != cache_dir().resolve():
            return False
        meta = json.loads(mf.read_text())
        if meta.get(key) and (stale is None or not stale(meta[key])):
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
    return amend_cached(mf, 'tensors_sha256', tensors_digest(tensors))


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
