"""DecNet checkpoints (``decnet.safetensors`` + ``decnet.json``, see
:mod:`anc_core.checkpoint`): the config's ranges (fs equal to the set's, tau below its
primary delay, a finite scale > 0, sizes in range) and the inference network."""

from __future__ import annotations

import math
import pathlib

from ..checkpoint import CheckpointError, amend_cached, check_paths, load_raw
from ..paths import PathSet
from .infer import DecNetInference

WEIGHTS = 'decnet.safetensors'
META = 'decnet.json'
TENSORS = ('W1', 'b1', 'W2', 'b2')


def adopt_plant(model_dir, plant: dict) -> bool:
    """Record the measured decoupled plant in a cached checkpoint written before decnet.json
    carried it, or whose band an older rule chose (then the next build reads its band
    instead of measuring)."""
    return amend_cached(pathlib.Path(model_dir) / META, 'decoupled_plant', plant,
                        stale=lambda old: old.get('band_rule') != plant.get('band_rule'))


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
    if config.get('target', 'delay') not in ('delay', 'crosstalk', 'allpass', 'equalize'):
        raise CheckpointError(f'{where}: config target must be delay, crosstalk, allpass or '
                              f'equalize, got '
                              f'{config.get("target")!r}')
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
