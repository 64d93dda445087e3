"""Where things computed once are kept: $ANC_CACHE_DIR, else $XDG_CACHE_HOME/anc or
~/.cache/anc (models trained on first use, built-in path sets, tuned steps)."""

from __future__ import annotations

import hashlib
import json
import os
import pathlib


def holds_model(d: str | pathlib.Path, name: str) -> bool:
    """Whether directory ``d`` holds the checkpoint ``name`` (NAME.safetensors and
    NAME.json, see :mod:`anc_core.checkpoint`)."""
    d = pathlib.Path(d)
    return (d / f'{name}.safetensors').is_file() and (d / f'{name}.json').is_file()


def cache_dir() -> pathlib.Path:
    env = os.environ.get('ANC_CACHE_DIR')
    if env:
        return pathlib.Path(env)
    return pathlib.Path(os.environ.get('XDG_CACHE_HOME', pathlib.Path.home() / '.cache')) / 'anc'


def model_key(name: str, ps, parts: list, tag: str = '') -> str:
    """The cache directory name of a model ``name`` trained on path set ``ps``: its name,
    ``tag`` (e.g. the noise), its SHA-256 prefix and a hash of ``parts`` (the JSON-able
    configurations and anything else the weights depend on)."""
    blob = json.dumps(parts, sort_keys=True)
    label = f'{ps.name}-{tag}' if tag else ps.name
    return f'{name}-{label}-{ps.digest()[:12]}-{hashlib.sha256(blob.encode()).hexdigest()[:8]}'
