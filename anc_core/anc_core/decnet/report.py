"""Decoupling quality of a decoupler G (DecNet or inverse filters) on a path set.

For each input channel j alone (white, at the decoupler's nominal level), the microphone
signals S * G(y_w) are compared with the decoupler's target at mic j (direct residual:
y_wj(n - tau) for the delay target, t_jj * y_wj(n - tau) for the others, t_jj what the
target leaves of s_jj, :func:`anc_core.inverse.direct_target`) and with silence at the
other mics (crosstalk). Values in dB relative to the input power.
Through a nonlinear loudspeaker (``curve``) the mics hear S * f(G(y_w)): the residual then
holds the distortion too, at the level measured.
"""

from __future__ import annotations

import numpy as np

from ..paths import PathSet
from ..plant import StreamingFIR


def decoupling_report(decoupler, ps: PathSet, n: int = 8192, seed: int = 12345,
                      level: float | None = None, curve=None, target: str | None = None) -> dict:
    """``decoupler``: streaming callable (K, N) -> (K, N) with ``tau``, ``reset()``;
    ``curve``: the loudspeakers' curve (a resolved Loudspeaker in the decoupler's units;
    None or linear: none) between it and S; ``target``: what S * decoupler is meant to
    equal (default: the decoupler's own ``target``, else 'delay')."""
    from ..inverse import direct_target

    K, tau = ps.K, int(decoupler.tau)
    target_kind = target or getattr(decoupler, 'target', None) or 'delay'
    level = float(level if level is not None else getattr(decoupler, 'scale', 1.0))
    rng = np.random.default_rng(seed)
    warm = 256
    res = np.zeros((K, K))
    for j in range(K):
        y_w = np.zeros((K, n + warm))
        y_w[j] = level * rng.standard_normal(n + warm)
        decoupler.reset()
        u = decoupler(y_w)
        decoupler.reset()
        if curve is not None and not curve.linear:
            u = curve.apply(u)
        y = StreamingFIR(ps.secondary)(u)
        target = np.zeros_like(y_w)
        want = y_w[j] if target_kind == 'delay' else StreamingFIR(
            direct_target(ps.secondary[j, j], target_kind)[None, None, :])(y_w[j][None])[0]
        target[j, tau:] = want[:-tau] if tau else want
        p_in = np.mean(y_w[j, warm:] ** 2)
        for k in range(K):
            err = (y[k] - target[k])[warm:]
            res[k, j] = 10 * np.log10(max(np.mean(err ** 2), 1e-30) / p_in)
    direct = [round(float(res[k, k]), 2) for k in range(K)]
    cross = [round(float(res[k, j]), 2) for k in range(K) for j in range(K) if k != j]
    out = {'direct_residual_db': direct, 'crosstalk_db': cross,
           'matrix_db': np.round(res, 2).tolist(), 'tau': tau, 'level': level,
           'target': target_kind}
    if curve is not None and not curve.linear:
        # all inputs at once, as in a session: f acts on the sum of every input's drive
        y_w = level * rng.standard_normal((K, n + warm))
        decoupler.reset()
        y = StreamingFIR(ps.secondary)(curve.apply(decoupler(y_w)))
        decoupler.reset()
        err = (y[:, tau:] - y_w[:, :y_w.shape[1] - tau])[:, warm:]
        p_in = np.mean(y_w[:, warm:] ** 2, axis=1)
        out['joint_residual_db'] = [round(float(v), 2) for v in 10 * np.log10(
            np.maximum(np.mean(err ** 2, axis=1), 1e-30) / p_in)]
        out['curve'] = curve.spec()
    return out
