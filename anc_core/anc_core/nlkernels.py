"""Compiled (numba) kernels of the nonlinear-ANC baselines (:mod:`anc_core.controllers.
nonlinear`): the THF-FxLMS update with a per-sample gain per loudspeaker, the
functional-link expansion of the reference, the second-order Volterra FxLMS, and their
fused closed loops.

They keep the invariants of :mod:`anc_core.kernels` and are built from its pieces: the
histories are written backwards (``push_rev``, the newest sample at the lowest index), every
FIR dot product is ``dot_fast_fwd_at`` and every weight update ``axpy*_fwd`` (four errors
per pass over the weights, k = 0, 1, .. in that order), the normalized step is
``fx_adapt``'s (the regressors' running window power, its long-term average, ``eps``
relative to it). So one output sample is always the same sequence of floating-point
operations whatever the framing, and the fused loops, which call the same inlined frame
kernels and the plant of ``kernels._plant_and_adapt`` (the loudspeakers' curve
``speaker_frame``, the secondary paths ``fir_stream``, e = (d + y) + eta), equal the
frame-wise ``drive``/``adapt`` calls of :class:`anc_core.plant.Plant` bit for bit.

- ``thf_adapt`` is ``fx_adapt`` (centralized) with speaker l's step times
  g_l(n) = 1 - tanh(beta u_l(n))^2: with beta = 0, g = 1 exactly and the update is
  c_fxlms's to the bit.
- ``flann_expand`` is memoryless, elementwise scalar ``math.sin``/``math.cos`` (no vector
  math library: the same bits for a frame and for the whole signal), so the fused FLANN
  loop expands the whole reference first and runs ``kernels.fx_closed_loop`` on it.
- The Volterra kernels hold two weight banks: the linear one (K, R, L) on the reference
  and the quadratic one (K, R M, M) on the products q_rm(n) = x_r(n) x_r(n - m) / s,
  m < M, kept in their own history (computed once per sample in the drive, from the
  reference's history), with one normalized step per speaker from the power of both banks'
  filtered references.

Tested in ``tests/core/test_nonlinear_baselines.py``: each baseline against its plain
numpy per-sample loop in :mod:`anc_core.reference` (frames 1 and 32, linear and
nonlinear loudspeakers, relative difference below 1e-9), the fused loops against the
frame loop bit for bit, THF without a curve equal to c_fxlms bit for bit; their speed
against the numpy loops is in ``make bench``.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .kernels import (
    _JIT,
    _plant_and_adapt,
    axpy2_fwd,
    axpy4_fwd,
    axpy_fwd,
    dot_fast_fwd_at,
    fx_drive,
    push_rev,
)


@numba.njit(inline='always', **_JIT)
def _filtered_refs(S_hat, xb, xs, R, fb, jf, Lw, power, p0, normalized):
    """fb[(k K + l) R + r, jf] = S_hat[k, l] . x_r(xs ..) for every k, l and r < R (the
    filtered references of one sample; ``xb`` a history written backwards, ``xs`` its
    newest sample), and with ``normalized`` the running powers of their windows of ``Lw``
    samples, power[k, l, p0 + r] (the sample that leaves the window is fb[row, jf + Lw])."""
    K = S_hat.shape[0]
    Ls = S_hat.shape[2]
    for k in range(K):
        for l in range(K):
            for r in range(R):
                row = (k * K + l) * R + r
                v = dot_fast_fwd_at(S_hat, k, l, xb, r, xs, Ls)
                if normalized:
                    old = fb[row, jf + Lw]
                    power[k, l, p0 + r] += v * v - old * old
                fb[row, jf] = v


@numba.njit(inline='always', **_JIT)
def _step(power, l, mu, eps, normalized, L):
    """Speaker l's step: mu, or with ``normalized`` mu / (eps avg_l + p_l), p_l the sum of
    power[k, l, :] over k (then the channels), avg_l its long-term level (power[K, l, 0],
    rising over about 8 L samples, falling over about 4096 L): ``fx_adapt``'s."""
    if not normalized:
        return mu
    K = power.shape[1]
    C = power.shape[2]
    p = 0.0
    for k in range(K):
        for r in range(C):
            p += power[k, l, r]
    p = max(p, 0.0)
    avg = power[K, l, 0]
    if p > avg:
        avg += (p - avg) / (8.0 * L)
    else:
        avg += (p - avg) / (4096.0 * L)
    power[K, l, 0] = avg
    den = eps * avg + p
    return mu / den if den > 0.0 else 0.0


@numba.njit(inline='always', **_JIT)
def _update(W, l, R, g, e, col, fb, jf, Lw, leak, scale):
    """W[l, r, :Lw] <- scale W[l, r] - g sum_k e_k(col) fb[(k K + l) R + r, jf ..] for
    r < R (the leakage's ``scale`` applied where ``leak`` != 0), four errors per pass."""
    K = e.shape[0]
    for r in range(R):
        if leak != 0.0:
            for i in range(Lw):
                W[l, r, i] *= scale
        k = 0
        while k + 4 <= K:
            axpy4_fwd(W, l, r, g * e[k, col], g * e[k + 1, col], g * e[k + 2, col],
                      g * e[k + 3, col], fb, (k * K + l) * R + r, ((k + 1) * K + l) * R + r,
                      ((k + 2) * K + l) * R + r, ((k + 3) * K + l) * R + r, jf, Lw)
            k += 4
        if k + 2 <= K:
            axpy2_fwd(W, l, r, g * e[k, col], fb, (k * K + l) * R + r, g * e[k + 1, col],
                      ((k + 1) * K + l) * R + r, jf, Lw)
            k += 2
        if k < K:
            axpy_fwd(W, l, r, g * e[k, col], fb, (k * K + l) * R + r, jf, Lw)


@numba.njit(inline='always', **_JIT)
def _leak_scale(m, leak, power, l, normalized):
    """fx_adapt's leakage factor: 1 - m leak (times the regressors' level when
    normalized)."""
    K = power.shape[1]
    return 1.0 - m * leak * (power[K, l, 0] if normalized else 1.0)


# -- THF-FxLMS --------------------------------------------------------------------------------
@numba.njit(inline='always', **_JIT)
def thf_adapt(W, xb, fb, pos, S_hat, e, u, beta, off, N, mu, leak, eps, normalized, power):
    """The centralized FxLMS updates of ``kernels.fx_adapt`` over the frame of the last
    ``fx_drive`` (the same histories and powers), speaker l's step times
    g_l(n) = 1 - tanh(beta u_l(n))^2, the slope of the loudspeaker model alpha tanh(beta u)
    at the drive u_l(n) = u[l, off + n] over its slope at 0. The leakage uses the step
    without the gain."""
    K, R, L = W.shape
    ixn = pos[0] + N - 1  # the newest reference sample at the frame's first sample
    jf = push_rev(fb, pos, 1, L, N)
    for n in range(N):
        jf -= 1
        _filtered_refs(S_hat, xb, ixn - n, R, fb, jf, L, power, 0, normalized)
        for l in range(K):
            m = _step(power, l, mu, eps, normalized, L)
            t = math.tanh(beta * u[l, off + n])
            g = 1.0 - t * t
            scale = _leak_scale(m, leak, power, l, normalized) if leak != 0.0 else 1.0
            _update(W, l, R, m * g, e, off + n, fb, jf, L, leak, scale)
    pos[1] = jf


@numba.njit(**_JIT)
def thf_closed_loop(W, xb, fb, pos, S_hat, mu, leak, eps, normalized, power, beta, S, ub,
                    upos, sk, spar, x, d, eta, frame, u_out, e_out):
    """THF-FxLMS's closed loop, frame by frame: ``fx_drive``, the plant of
    ``kernels._plant_and_adapt`` (loudspeakers of kind ``sk``, secondary paths, error), then
    ``thf_adapt`` with the frame's drives."""
    K = S.shape[0]
    total = x.shape[1]
    y = np.empty((K, total))
    v = np.empty((K, total if sk != 0 else 0))
    b0 = 0
    while b0 < total:
        N = min(frame, total - b0)
        fx_drive(W, xb, pos, x, u_out, b0, N)
        _plant_and_adapt(W, xb, fb, pos, S_hat, mu, leak, eps, normalized, False, power,
                         False, S, ub, upos, sk, spar, v, u_out, y, d, eta, e_out, b0, N)
        thf_adapt(W, xb, fb, pos, S_hat, e_out, u_out, beta, b0, N, mu, leak, eps,
                  normalized, power)
        b0 += N


# -- FLANN: the trigonometric expansion ----------------------------------------------------------
@numba.njit(**_JIT)
def flann_expand(x, P, s, w, out, off, N):
    """The functional-link expansion of x[:, off:off+N] (R, .) into out[:, off:off+N]
    (R (2P + 1), .): channel r (2P + 1) is x_r, then for p = 1 .. P the channels
    s sin(p w x_r) and s cos(p w x_r) (w = pi / (spread s): the channels keep the level s of
    the reference). Scalar libm calls, elementwise: any framing gives the same bits."""
    R = x.shape[0]
    C = 2 * P + 1
    for r in range(R):
        for n in range(off, off + N):
            xv = x[r, n]
            out[r * C, n] = xv
            for p in range(1, P + 1):
                a = (p * w) * xv
                out[r * C + 2 * p - 1, n] = s * math.sin(a)
                out[r * C + 2 * p, n] = s * math.cos(a)


# -- the second-order Volterra FxLMS ----------------------------------------------------------
@numba.njit(inline='always', **_JIT)
def volterra_drive(Wl, Wq, xb, qb, pos, x, u, off, N, inv_s):
    """u[l, n] = sum_r Wl[l, r] . x_r(n .. n-L+1) + sum_{r, m} Wq[l, r M + m] .
    q_rm(n .. n-M+1), the weights frozen over the frame x[:, off:off+N], with
    q_rm(n) = (x_r(n) x_r(n - m)) / s (``inv_s`` = 1 / s), m < M. Histories written
    backwards: ``xb`` (R, .) keeps pos[2] samples (max(L, Ls, M)), ``qb`` (R M, .) pos[5]
    (max(M, Ls)); pos[0] and pos[3] their newest samples."""
    K, R, L = Wl.shape
    RM = Wq.shape[1]
    M = Wq.shape[2]
    jx = push_rev(xb, pos, 0, pos[2], N)
    for c in range(R):
        for n in range(N):
            xb[c, jx - 1 - n] = x[c, off + n]
    jq = push_rev(qb, pos, 3, pos[5], N)
    for n in range(N):
        ix = jx - 1 - n
        for r in range(R):
            x0 = xb[r, ix]
            for m in range(M):
                qb[r * M + m, jq - 1 - n] = (x0 * xb[r, ix + m]) * inv_s
    for n in range(N):
        sx = jx - 1 - n
        sq = jq - 1 - n
        for o in range(K):
            acc = 0.0
            for i in range(R):
                acc += dot_fast_fwd_at(Wl, o, i, xb, i, sx, L)
            for c in range(RM):
                acc += dot_fast_fwd_at(Wq, o, c, qb, c, sq, M)
            u[o, off + n] = acc
    pos[0] = jx - N
    pos[3] = jq - N


@numba.njit(inline='always', **_JIT)
def volterra_adapt(Wl, Wq, xb, qb, fb, fq, pos, S_hat, e, off, N, mu, leak, eps, normalized,
                   power):
    """The filtered-reference LMS updates of both banks over the frame of the last
    ``volterra_drive``: per sample n, the filtered references S_hat[k, l] * x_r into ``fb``
    (K K R, .; windows of L) and S_hat[k, l] * q_rm into ``fq`` (K K R M, .; windows of M),
    speaker l's step from the power of both (power (K + 1, K, R + R M): the linear channels
    first, then the quadratic ones; power[K, l, 0] the average), then
    Wl[l, r] -= m_l sum_k e_k(n) xf_klr(n ..) and Wq[l, c] -= m_l sum_k e_k(n) qf_klc(n ..).
    pos[1] and pos[4]: the two filtered histories' newest samples."""
    K, R, L = Wl.shape
    RM = Wq.shape[1]
    M = Wq.shape[2]
    ixn = pos[0] + N - 1
    iqn = pos[3] + N - 1
    jf = push_rev(fb, pos, 1, L, N)
    jg = push_rev(fq, pos, 4, M, N)
    for n in range(N):
        jf -= 1
        jg -= 1
        _filtered_refs(S_hat, xb, ixn - n, R, fb, jf, L, power, 0, normalized)
        _filtered_refs(S_hat, qb, iqn - n, RM, fq, jg, M, power, R, normalized)
        for l in range(K):
            m = _step(power, l, mu, eps, normalized, L)
            scale = _leak_scale(m, leak, power, l, normalized) if leak != 0.0 else 1.0
            _update(Wl, l, R, m, e, off + n, fb, jf, L, leak, scale)
            _update(Wq, l, RM, m, e, off + n, fq, jg, M, leak, scale)
    pos[1] = jf
    pos[4] = jg


@numba.njit(**_JIT)
def volterra_closed_loop(Wl, Wq, xb, qb, fb, fq, pos, S_hat, mu, leak, eps, normalized,
                         power, inv_s, S, ub, upos, sk, spar, x, d, eta, frame, u_out, e_out):
    """The Volterra FxLMS closed loop, frame by frame: ``volterra_drive``, the plant of
    ``kernels._plant_and_adapt``, ``volterra_adapt``."""
    K = S.shape[0]
    total = x.shape[1]
    y = np.empty((K, total))
    v = np.empty((K, total if sk != 0 else 0))
    b0 = 0
    while b0 < total:
        N = min(frame, total - b0)
        volterra_drive(Wl, Wq, xb, qb, pos, x, u_out, b0, N, inv_s)
        _plant_and_adapt(Wl, xb, fb, pos, S_hat, mu, leak, eps, normalized, False, power,
                         False, S, ub, upos, sk, spar, v, u_out, y, d, eta, e_out, b0, N)
        volterra_adapt(Wl, Wq, xb, qb, fb, fq, pos, S_hat, e_out, b0, N, mu, leak, eps,
                       normalized, power)
        b0 += N
