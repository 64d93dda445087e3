"""Output files: JSON with NaN/Inf as null (every file standard JSON), and the learning
curves of the experiments as CSV."""

from __future__ import annotations

import csv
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


def write_curves(path: str | pathlib.Path, t: np.ndarray, curves: dict) -> pathlib.Path:
    """``time_s`` and one column per curve (name: a power curve, written in dB), 3
    decimals, in the dict's order."""
    from .metrics import db

    path = pathlib.Path(path)
    with open(path, 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(['time_s', *curves])
        for i in range(len(t)):
            w.writerow([f'{t[i]:.3f}'] + [f'{db(c[i]):.3f}' for c in curves.values()])
    return path
