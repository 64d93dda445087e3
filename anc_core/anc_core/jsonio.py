"""JSON output helpers: NaN/Inf become null so that every file is standard JSON."""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np


def json_safe(v):
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return v if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.ndarray):
        return json_safe(v.tolist())
    if isinstance(v, dict):
        return {k: json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_safe(x) for x in v]
    return v


def write_json(path: str | pathlib.Path, obj, indent: int = 1) -> pathlib.Path:
    path = pathlib.Path(path)
    path.write_text(json.dumps(json_safe(obj), indent=indent, allow_nan=False))
    return path
