"""The levels a session's figures start from: the reference's RMS and the loudspeaker
drive that cancelling the disturbance needs (the drives' clip and the loudspeaker's
reference drive both scale with it)."""

from __future__ import annotations

import numpy as np

from .errors import ControllerError
from .paths import PathSet


def reference_level(reference_rms) -> float:
    """One RMS level for the reference signal(s): 1.0 (a unit-variance reference) when the
    session does not know it."""
    if reference_rms is None:
        return 1.0
    r = np.atleast_1d(np.asarray(reference_rms, dtype=np.float64))
    if r.size == 0 or not np.all(np.isfinite(r)) or np.any(r < 0):
        raise ControllerError(f'reference_rms must be finite and >= 0, got {reference_rms!r}')
    level = float(np.sqrt(np.mean(r ** 2)))
    return level if level > 0 else 1.0


def required_drive_rms(ps: PathSet, reference_rms=None) -> float:
    """RMS speaker drive that cancelling the disturbance needs, to first order: the
    reference level times sqrt(mean primary energy / mean direct secondary energy)."""
    idx = np.arange(ps.K)
    e_p = float(np.mean(np.sum(ps.primary ** 2, axis=(1, 2))))
    e_s = float(np.mean(np.sum(ps.secondary[idx, idx] ** 2, axis=-1)))
    return reference_level(reference_rms) * float(np.sqrt(e_p / e_s))
