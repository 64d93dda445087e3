"""Where things computed once are kept: $ANC_CACHE_DIR, else $XDG_CACHE_HOME/anc or
~/.cache/anc (models trained on first use, built-in path sets, tuned steps)."""

from __future__ import annotations

import os
import pathlib


def holds_model(d: str | pathlib.Path, name: str) -> bool:
    """Whether directory ``d`` holds the checkpoint ``name`` (NAME.safetensors and
    NAME.json, see :mod:`anc_core.decnet.checkpoint`)."""
    d = pathlib.Path(d)
    return (d / f'{name}.safetensors').is_file() and (d / f'{name}.json').is_file()


def cache_dir() -> pathlib.Path:
    env = os.environ.get('ANC_CACHE_DIR')
    if env:
        return pathlib.Path(env)
    return pathlib.Path(os.environ.get('XDG_CACHE_HOME', pathlib.Path.home() / '.cache')) / 'anc'
