"""DecNet checkpoints: ``decnet.safetensors`` (weights) + ``decnet.json`` (config, the path
set's hash, the training curve). Never a pickle. Loading needs no torch."""

from __future__ import annotations

import json
import pathlib
import shutil
import tempfile

import numpy as np
from safetensors.numpy import load_file, save_file

from ..cache import cache_dir, holds_model  # noqa: F401  (cache_dir re-exported)
from ..paths import PathSet
from .infer import DecNetInference

WEIGHTS = 'decnet.safetensors'
META = 'decnet.json'
TENSORS = ('W1', 'b1', 'W2', 'b2')


class CheckpointError(ValueError):
    """A missing, corrupt or mismatched DecNet checkpoint."""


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
    try:
        return DecNetInference(tensors, meta['config'])
    except (KeyError, ValueError) as exc:
        raise CheckpointError(f'{model_dir}: inconsistent checkpoint ({exc})') from None
