"""Compiled (numba) streaming kernels shared by the plant, the controllers and the engine.

Every kernel works on explicit state: a history buffer ``buf`` (C, HB) and a position
``pos[i]``. The plant's and the decoupler's FIR inputs are kept in time order (a frame is
appended; when the buffer is full the last ``keep`` samples move to the front); the LMS
histories (the reference, the filtered references) are written backwards, the newest
sample at the lowest index (when the front is reached the newest ``keep`` samples move
to the end), so that the LMS weights and their windows are both read forward. The
arithmetic for one output sample is always the same sequence of floating-point
operations, whatever the framing, so frame-by-frame processing equals whole-signal
processing bit for bit, and the fused closed loop of :mod:`anc_core.engine` equals the
frame-wise ``drive``/``adapt`` calls bit for bit.

The frame kernels are inlined into the fused loops (``inline='always'``): at frame size 1
the calls with their many array arguments had cost as much as the arithmetic (measured:
c_fxlms 597x -> 1147x real time in back-to-back runs).

Every FIR dot product (the drive, the filtered references, the plant, the FIR decoupler)
is ``dot_fast_fwd_at``, the one function compiled with reassociation and contraction
(FMA), so LLVM vectorizes it; the FIR taps are stored reversed in time
(:attr:`anc_core.plant.StreamingFIR.hr`) so that taps and window run the same way. The
update takes four filtered references per pass over the weights (``axpy4_fwd``). The
``*_at`` and ``*_fwd`` helpers index the 3-D/2-D arrays directly instead of taking row
views, whose reference counting cost more than the arithmetic at frame size 1. Measured
on ``cabin8`` (K = 8, L 160, frame 1, one thread, alternated with the kernels that kept
the histories in time order and the plant strict; ``python -m anc_core.bench.cfxlms``):
c_fxlms 99-145x -> 128-205x real time, inverse_fxlms 97-136x -> 185-250x (docs/cabin.md
says where the rest goes).

The DecNet kernels are float32 and sum every hidden unit over its window in one fixed
order (the oldest sample first, one FMA per row, no reassociation, the rows of A in memory
order: walked backwards they ran 2.4x slower), tanh is a vectorizable rational
approximation (``tanh32``) and each output tile's dot product one compiled ``_dotf``: the
batched kernel (``decnet_batch``, whole frames, four samples per pass over tiles of _QT
hidden units that stay in cache) and the per-sample kernel (``decnet_forward``, shared
with the fused ``decnet_closed_loop``) give the same bits at any framing. Measured on the
K = 8 cabin DecNet (D = 32, H = 512, 1.1 M multiply-adds per sample), one thread, against
the BLAS frame path and the earlier per-sample kernel in alternate runs: decnet_lms
2.9x -> 8.2x real time at frame 32, 4.8x -> 5.2x at frame 1 (the kernels alone: 52 and
95 us per sample, about 43 % and 24 % of the core's AVX2 FMA peak at 3 GHz).

Conventions: ``h[o, i, j]`` is the tap j of the FIR from input i to output o;
``W[l, r, i]`` multiplies ``x_r(n - i)`` in the drive of speaker l.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_JIT = dict(cache=True, nogil=True, error_model='numpy', boundscheck=False)


_U1 = np.uint64(1)
_U2 = np.uint64(2)
_U3 = np.uint64(3)
_U4 = np.uint64(4)
_U5 = np.uint64(5)
_U6 = np.uint64(6)
_U7 = np.uint64(7)


@numba.njit(fastmath={'reassoc', 'contract'}, **_JIT)
def dot_fast_fwd_at(hr, o, i, buf, c, start, n):
    """sum_j hr[o, i, j] * buf[c, start + j] for j < n, both read forward, summed in the
    order LLVM vectorizes it. Reassociation and contraction are allowed only inside this
    function (LLVM keeps fast-math flags per instruction, so the callers stay strict); the
    result is deterministic and framing-independent. With ``hr`` the taps reversed in time
    and ``start`` the window's oldest sample, this is the FIR output at start + n - 1."""
    a = 0.0
    us = np.uint64(start)
    uo = np.uint64(o)
    ui = np.uint64(i)
    uc = np.uint64(c)
    for j in range(n):
        uj = np.uint64(j)
        a += hr[uo, ui, uj] * buf[uc, us + uj]
    return a


@numba.njit(inline='always', **_JIT)
def axpy_fwd(W, l, r, g, f, row, start, n):
    """W[l, r, i] -= g * f[row, start + i] for i < n."""
    us = np.uint64(start)
    ul, ur, uw = np.uint64(l), np.uint64(r), np.uint64(row)
    for i in range(n):
        ui = np.uint64(i)
        W[ul, ur, ui] -= g * f[uw, us + ui]


@numba.njit(inline='always', **_JIT)
def axpy2_fwd(W, l, r, g0, f, row0, g1, row1, start, n):
    """W[l, r, i] -= g0 * f[row0, start + i] + g1 * f[row1, start + i] for i < n."""
    us = np.uint64(start)
    ul, ur, u0, u1 = np.uint64(l), np.uint64(r), np.uint64(row0), np.uint64(row1)
    for i in range(n):
        ui = np.uint64(i)
        W[ul, ur, ui] -= g0 * f[u0, us + ui] + g1 * f[u1, us + ui]


@numba.njit(inline='always', **_JIT)
def axpy4_fwd(W, l, r, g0, g1, g2, g3, f, row0, row1, row2, row3, start, n):
    """W[l, r, i] -= (g0 f[row0, start + i] + g1 f[row1, ..]) + (g2 f[row2, ..] +
    g3 f[row3, ..]) for i < n: four filtered references per pass over W."""
    us = np.uint64(start)
    ul, ur = np.uint64(l), np.uint64(r)
    u0, u1, u2, u3 = np.uint64(row0), np.uint64(row1), np.uint64(row2), np.uint64(row3)
    for i in range(n):
        ui = np.uint64(i)
        e = us + ui
        W[ul, ur, ui] -= (g0 * f[u0, e] + g1 * f[u1, e]) + (g2 * f[u2, e] + g3 * f[u3, e])


@numba.njit(inline='always', **_JIT)
def push_rev(buf, pos, slot, keep, N):
    """Make room for N samples in front of the newest of ``buf`` (C, HB), a history written
    backwards (newest at the lowest index, ``pos[slot]``): when fewer than N indices are
    left the last ``keep`` samples move to the end. Returns the newest sample's index."""
    C, HB = buf.shape
    jf = pos[slot]
    if jf - N < 0:
        for c in range(C):
            for j in range(keep - 1, -1, -1):  # backwards: the ranges may overlap
                buf[c, HB - keep + j] = buf[c, jf + j]
        jf = HB - keep
        pos[slot] = jf
    return jf


@numba.njit(inline='always', **_JIT)
def push(buf, pos, slot, frame, off, N, keep):
    """Append ``frame[:, off:off+N]`` to ``buf`` (C, HB); returns the frame's first index."""
    C, HB = buf.shape
    ix = pos[slot]
    if ix + N > HB:
        for c in range(C):
            for j in range(keep):
                buf[c, j] = buf[c, ix - keep + j]
        ix = keep
    for c in range(C):
        for n in range(N):
            buf[c, ix + n] = frame[c, off + n]
    pos[slot] = ix + N
    return ix


@numba.njit(inline='always', **_JIT)
def fir_stream(hr, buf, pos, x, y, off, N):
    """Streaming MIMO FIR over x[:, off:off+N] into y[:, off:off+N]:
    y[o, n] = sum_i sum_j h[o, i, j] x_i(n - j), given ``hr`` = h reversed in time
    (:attr:`anc_core.plant.StreamingFIR.hr`), so taps and window are both read forward
    with ``dot_fast_fwd_at``. ``buf`` keeps Lh past samples."""
    O, I, Lh = hr.shape
    ix = push(buf, pos, 0, x, off, N, Lh)
    for n in range(N):
        start = ix + n - Lh + 1
        for o in range(O):
            acc = 0.0
            for i in range(I):
                acc += dot_fast_fwd_at(hr, o, i, buf, i, start, Lh)
            y[o, off + n] = acc


@numba.njit(inline='always', **_JIT)
def fx_drive(W, xb, pos, x, u, off, N):
    """u[l, n] = sum_r W[l, r] . x_r(n .. n-L+1) with W frozen over the frame
    (frame = x[:, off:off+N], output into u[:, off:off+N]). ``xb`` (R, HB) is the
    reference's history written backwards: ``xb[r, pos[0] + i]`` is x_r(newest - i), so W
    and the window are both read forward; it keeps pos[2] samples (max(L, Ls): the
    filtered references of fx_adapt read the same history)."""
    K, R, L = W.shape
    jx = push_rev(xb, pos, 0, pos[2], N)
    for c in range(R):
        for n in range(N):
            xb[c, jx - 1 - n] = x[c, off + n]
    for n in range(N):
        start = jx - 1 - n
        for o in range(K):
            acc = 0.0
            for i in range(R):
                acc += dot_fast_fwd_at(W, o, i, xb, i, start, L)
            u[o, off + n] = acc
    pos[0] = jx - N


@numba.njit(inline='always', **_JIT)
def fx_adapt(W, xb, fb, pos, S_hat, e, off, N, mu, leak, eps, normalized, dc, power):
    """Per-sample (filtered-x) LMS updates over the frame of the last ``fx_drive``.

    For each sample n of the frame, in order:
      xf_klr(n) = S_hat[k, l] . x_r(n .. n-Ls+1)          (filtered reference)
      mu_l = mu / (eps avg_l(n) + power_l(n)) if normalized else mu
             (power_l = sum_{k,r} |xf_klr(n .. n-L+1)|^2, the regressors' squared norm;
              avg_l: its long-term level, an exponential average that rises over about
              8 L samples and falls over about 4096 L: a reference that goes nearly silent
              does not turn the normalized step into a huge one)
      W[l, r] <- (1 - mu_l leak') W[l, r] - mu_l sum_k e_k(n) xf_klr(n .. n-L+1)
             (leak' = leak, or leak avg_l(n) when normalized: about 1 - mu leak per sample)
    With ``dc`` only k == l is used (decentralized). ``power`` (K + 1, K, R): rows 0..K-1
    hold the running window powers, ``power[K, l, 0]`` the average avg_l. The
    regularization ``eps`` is relative to that average, so the normalized step does not
    depend on the gains of the paths or the level of the reference; a regressor that is
    exactly zero gives no update. ``fb`` (K*K*R, HB) is the filtered-reference history,
    row (k*K + l)*R + r, written backwards: ``fb[row, pos[1] + i]`` is xf(n - i), so the
    update reads W and the history forward (the sum over k four references per pass, in
    the order k = 0, 1, ..).
    """
    K, R, L = W.shape
    Ls = S_hat.shape[2]
    ixn = pos[0] + N - 1  # the newest reference sample at the frame's first sample
    jf = push_rev(fb, pos, 1, L, N)
    for n in range(N):
        xs = ixn - n
        jf -= 1
        for k in range(K):
            for l in range(K):
                if dc and k != l:
                    continue
                for r in range(R):
                    row = (k * K + l) * R + r
                    v = dot_fast_fwd_at(S_hat, k, l, xb, r, xs, Ls)
                    if normalized:
                        old = fb[row, jf + L]
                        power[k, l, r] += v * v - old * old
                    fb[row, jf] = v
        for l in range(K):
            m = mu
            if normalized:
                p = 0.0
                for k in range(K):
                    if dc and k != l:
                        continue
                    for r in range(R):
                        p += power[k, l, r]
                p = max(p, 0.0)
                avg = power[K, l, 0]
                if p > avg:
                    avg += (p - avg) / (8.0 * L)
                else:
                    avg += (p - avg) / (4096.0 * L)
                power[K, l, 0] = avg
                den = eps * avg + p
                m = mu / den if den > 0.0 else 0.0
            for r in range(R):
                if leak != 0.0:
                    # normalized: relative to the regressors' long-term power, so about
                    # (1 - mu leak) per sample whatever the level
                    scale = 1.0 - m * leak * (power[K, l, 0] if normalized else 1.0)
                    for i in range(L):
                        W[l, r, i] *= scale
                if dc:
                    axpy_fwd(W, l, r, m * e[l, off + n], fb, (l * K + l) * R + r, jf, L)
                    continue
                k = 0
                while k + 4 <= K:
                    axpy4_fwd(W, l, r, m * e[k, off + n], m * e[k + 1, off + n],
                              m * e[k + 2, off + n], m * e[k + 3, off + n], fb,
                              (k * K + l) * R + r, ((k + 1) * K + l) * R + r,
                              ((k + 2) * K + l) * R + r, ((k + 3) * K + l) * R + r, jf, L)
                    k += 4
                if k + 2 <= K:
                    axpy2_fwd(W, l, r, m * e[k, off + n], fb, (k * K + l) * R + r,
                              m * e[k + 1, off + n], ((k + 1) * K + l) * R + r, jf, L)
                    k += 2
                if k < K:
                    axpy_fwd(W, l, r, m * e[k, off + n], fb, (k * K + l) * R + r, jf, L)
    pos[1] = jf


@numba.njit(inline='always', **_JIT)
def _plant_and_adapt(W, xb, fb, pos, S_hat, mu, leak, eps, normalized, dc, power, adapt,
                     S, ub, upos, sk, spar, v, u_out, y, d, eta, e_out, b0, N):
    """The plant's loudspeakers (``speaker_frame`` of kind ``sk`` into ``v``; kind 0 plays
    u as it is), its secondary paths, e = (d + y) + eta, then the LMS updates of the
    frame."""
    K = S.shape[0]
    if sk == 0:
        fir_stream(S, ub, upos, u_out, y, b0, N)
    else:
        speaker_frame(sk, spar, u_out, v, b0, N)
        fir_stream(S, ub, upos, v, y, b0, N)
    for k in range(K):
        for n in range(N):
            e_out[k, b0 + n] = (d[k, b0 + n] + y[k, b0 + n]) + eta[k, b0 + n]
    if adapt:
        fx_adapt(W, xb, fb, pos, S_hat, e_out, b0, N, mu, leak, eps, normalized, dc, power)


@numba.njit(**_JIT)
def fx_closed_loop(W, xb, fb, pos, S_hat, mu, leak, eps, normalized, dc, power, adapt,
                   S, ub, upos, sk, spar, ik, ipar, x, d, eta, frame, u_out, e_out):
    """The whole closed loop, frame by frame: drive, plant (loudspeakers of kind ``sk``,
    secondary paths), error, adapt. ``ik`` != 0: the drive passes the inverse of the curve
    ``(ik, ipar)`` before it plays (the ``oracle_inverse`` bound).

    Exactly the operations of ``Controller.drive``/``adapt`` and ``Plant.error`` in a
    Python frame loop, fused so that frame size 1 runs at compiled speed.
    """
    K = S.shape[0]
    total = x.shape[1]
    b0 = 0
    y = np.empty((K, total))
    v = np.empty((K, total if sk != 0 else 0))
    while b0 < total:
        N = min(frame, total - b0)
        fx_drive(W, xb, pos, x, u_out, b0, N)
        if ik != 0:
            speaker_inverse_frame(ik, ipar, u_out, u_out, b0, N)
        _plant_and_adapt(W, xb, fb, pos, S_hat, mu, leak, eps, normalized, dc, power, adapt,
                         S, ub, upos, sk, spar, v, u_out, y, d, eta, e_out, b0, N)
        b0 += N


@numba.njit(inline='always', **_JIT)
def _shift(buf, ix, keep):
    """Move the last ``keep`` samples before ``ix`` to the front; returns the new end."""
    for c in range(buf.shape[0]):
        for j in range(keep):
            buf[c, j] = buf[c, ix - keep + j]
    return keep


@numba.njit(**_JIT)
def fx2_sample_loop(W, xb, fb, pos, S_hat, mu, dc, adapt, Sr, ub, upos, x, d, eta, u_out,
                    e_out):
    """``fx_closed_loop`` at frame size 1 for K = 2, R = 1, plain step, no leakage, with
    the loops over speakers, mics and references unrolled: the same operations in the same
    order as the generic kernels (the fused-equals-frame-loop tests compare them bit for
    bit), without their per-frame bookkeeping."""
    total = x.shape[1]
    L = W.shape[2]
    Ls = S_hat.shape[2]
    Lp = Sr.shape[2]
    HBu = ub.shape[1]
    keep_x = pos[2]
    iu = upos[0]
    for n in range(total):
        ix = push_rev(xb, pos, 0, keep_x, 1) - 1
        xb[0, ix] = x[0, n]
        pos[0] = ix
        u0 = 0.0 + dot_fast_fwd_at(W, 0, 0, xb, 0, ix, L)
        u1 = 0.0 + dot_fast_fwd_at(W, 1, 0, xb, 0, ix, L)
        u_out[0, n] = u0
        u_out[1, n] = u1
        if iu + 1 > HBu:
            iu = _shift(ub, iu, Lp)
        ub[0, iu] = u0
        ub[1, iu] = u1
        us = iu - Lp + 1
        y0 = 0.0 + dot_fast_fwd_at(Sr, 0, 0, ub, 0, us, Lp)
        y0 += dot_fast_fwd_at(Sr, 0, 1, ub, 1, us, Lp)
        y1 = 0.0 + dot_fast_fwd_at(Sr, 1, 0, ub, 0, us, Lp)
        y1 += dot_fast_fwd_at(Sr, 1, 1, ub, 1, us, Lp)
        iu += 1
        e0 = (d[0, n] + y0) + eta[0, n]
        e1 = (d[1, n] + y1) + eta[1, n]
        e_out[0, n] = e0
        e_out[1, n] = e1
        if not adapt:
            continue
        jf = push_rev(fb, pos, 1, L, 1) - 1
        if dc:
            fb[0, jf] = dot_fast_fwd_at(S_hat, 0, 0, xb, 0, ix, Ls)
            fb[3, jf] = dot_fast_fwd_at(S_hat, 1, 1, xb, 0, ix, Ls)
            axpy_fwd(W, 0, 0, mu * e0, fb, 0, jf, L)
            axpy_fwd(W, 1, 0, mu * e1, fb, 3, jf, L)
        else:
            fb[0, jf] = dot_fast_fwd_at(S_hat, 0, 0, xb, 0, ix, Ls)
            fb[1, jf] = dot_fast_fwd_at(S_hat, 0, 1, xb, 0, ix, Ls)
            fb[2, jf] = dot_fast_fwd_at(S_hat, 1, 0, xb, 0, ix, Ls)
            fb[3, jf] = dot_fast_fwd_at(S_hat, 1, 1, xb, 0, ix, Ls)
            axpy2_fwd(W, 0, 0, mu * e0, fb, 0, mu * e1, 2, jf, L)
            axpy2_fwd(W, 1, 0, mu * e0, fb, 1, mu * e1, 3, jf, L)
        pos[1] = jf
    upos[0] = iu


def buffer_size(keep: int, frame: int) -> int:
    """History-buffer length for ``keep`` past samples plus frames of up to ``frame``."""
    return int(keep) + max(int(frame), 1024)


# -- the loudspeakers' curve (anc_core.loudspeaker) -----------------------------------------
_SQRT2 = np.sqrt(2.0)
_SQRT_HALF_PI = np.sqrt(np.pi / 2.0)


@numba.njit(inline='always', **_JIT)
def speaker_value(kind, par, u):
    """c f(u / c) for one drive sample: kind 1 sef (a = eta), 2 tanh (A, B), 3 clip (V);
    ``par`` = [c, a, b, 1 / c]; kind 0 returns u."""
    if kind == 1:
        a = par[1]
        return par[0] * (a * _SQRT_HALF_PI) * math.erf(u * par[3] / (_SQRT2 * a))
    if kind == 2:
        return par[0] * par[1] * math.tanh(par[2] * (u * par[3]))
    if kind == 3:
        return par[0] * min(max(u * par[3], -par[1]), par[1])
    return u


@numba.njit(**_JIT)
def speaker_frame(kind, par, u, v, off, N):
    """v[:, off:off+N] = c f(u[:, off:off+N] / c) (the plant's loudspeakers)."""
    for k in range(u.shape[0]):
        for n in range(off, off + N):
            v[k, n] = speaker_value(kind, par, u[k, n])


@numba.njit(inline='always', **_JIT)
def _erfinv(y):
    """erf^-1(y) for |y| < 1: Giles' single-precision approximation, then Newton steps on
    math.erf to double precision."""
    w = -math.log((1.0 - y) * (1.0 + y))
    if w < 5.0:
        w -= 2.5
        p = 2.81022636e-08
        p = 3.43273939e-07 + p * w
        p = -3.5233877e-06 + p * w
        p = -4.39150654e-06 + p * w
        p = 0.00021858087 + p * w
        p = -0.00125372503 + p * w
        p = -0.00417768164 + p * w
        p = 0.246640727 + p * w
        p = 1.50140941 + p * w
    else:
        w = math.sqrt(w) - 3.0
        p = -0.000200214257
        p = 0.000100950558 + p * w
        p = 0.00134934322 + p * w
        p = -0.00367342844 + p * w
        p = 0.00573950773 + p * w
        p = -0.0076224613 + p * w
        p = 0.00943887047 + p * w
        p = 1.00167406 + p * w
        p = 2.83297682 + p * w
    x = p * y
    for _ in range(3):
        x -= (math.erf(x) - y) / (1.1283791670955126 * math.exp(-x * x))
    return x


@numba.njit(inline='always', **_JIT)
def speaker_inverse_value(kind, par, v, edge):
    """u with c f(u / c) = v, v first clipped to ``edge`` x the curve's range."""
    if kind == 0:
        return v
    c, a = par[0], par[1]
    if kind == 1:
        top = c * a * _SQRT_HALF_PI
        r = min(max(v / top, -edge), edge)
        return c * (_SQRT2 * a) * _erfinv(r)
    if kind == 2:
        r = min(max(v / (c * a), -edge), edge)
        return c * math.atanh(r) / par[2]
    return min(max(v, -c * a), c * a)


@numba.njit(**_JIT)
def speaker_inverse_frame(kind, par, v, u, off, N):
    """u[:, off:off+N] = the curve's inverse of v[:, off:off+N] (see
    ``speaker_inverse_value``; edge 1 - 1e-6)."""
    for k in range(v.shape[0]):
        for n in range(off, off + N):
            u[k, n] = speaker_inverse_value(kind, par, v[k, n], 1.0 - 1e-6)


# tanh(x) for float32 as the rational function x p(x^2) / q(x^2) on x clamped to +-CLAMP
# (the coefficients of Eigen's generic_fast_tanh_float; max abs error 3.3e-7 against tanh
# over +-10, measured): branch-free float32 arithmetic that LLVM vectorizes, where
# np.tanh in a numba loop is a scalar libm call (measured: 13.5 -> 0.8 us per 2048).
_T_CLAMP = np.float32(7.90531110763549805)
_T_A1 = np.float32(4.89352455891786e-03)
_T_A3 = np.float32(6.37261928875436e-04)
_T_A5 = np.float32(1.48572235717979e-05)
_T_A7 = np.float32(5.12229709037114e-08)
_T_A9 = np.float32(-8.60467152213735e-11)
_T_A11 = np.float32(2.00018790482477e-13)
_T_A13 = np.float32(-2.76076847742355e-16)
_T_B0 = np.float32(4.89352518554385e-03)
_T_B2 = np.float32(2.26843463243900e-03)
_T_B4 = np.float32(1.18534705686654e-04)
_T_B6 = np.float32(1.19825839466702e-06)


@numba.njit(inline='always', **_JIT)
def tanh32(x):
    """float32 tanh to about 3e-7 absolute (see the coefficients above)."""
    x = min(max(x, -_T_CLAMP), _T_CLAMP)
    x2 = x * x
    p = _T_A13 * x2 + _T_A11
    p = p * x2 + _T_A9
    p = p * x2 + _T_A7
    p = p * x2 + _T_A5
    p = p * x2 + _T_A3
    p = p * x2 + _T_A1
    q = _T_B6 * x2 + _T_B4
    q = q * x2 + _T_B2
    q = q * x2 + _T_B0
    return (p * x) / q


# The batched DecNet kernel runs over tiles of _QT hidden units (a multiple of 8): the D
# rows of A over one tile (32 KiB at D = 32) stay in L1/L2 cache while they serve the
# frame's samples (measured at K = 8, frame 32: 71 us per sample at 256, 87 at 64).
_QT = 256


@numba.njit(inline='always', **_JIT)
def _hidden(A, j, buf, start, r_lo, r_hi, z, zo, q0, qn):
    """z[zo + q] += A[j, r, q0 + q] * buf[j, start + r] for q < qn and the rows
    r = r_lo .. r_hi - 1 in that order (``start``: the buffer index of the window's oldest
    sample, row 0; so the oldest sample first): one multiply-add per row and unit, fused
    where the caller allows contraction, so where the rows are split between calls does
    not change a bit. Eight rows per pass over z, in memory order (measured: rows walked
    backwards ran 2.4x slower, the hardware prefetch lost), unsigned indices."""
    uj = np.uint64(j)
    uq0 = np.uint64(q0)
    uzo = np.uint64(zo)
    r = r_lo
    while r + 8 <= r_hi:
        e = start + r
        v0 = buf[j, e]
        v1 = buf[j, e + 1]
        v2 = buf[j, e + 2]
        v3 = buf[j, e + 3]
        v4 = buf[j, e + 4]
        v5 = buf[j, e + 5]
        v6 = buf[j, e + 6]
        v7 = buf[j, e + 7]
        ur = np.uint64(r)
        for q in range(qn):
            uq = np.uint64(q)
            w = uq0 + uq
            s = z[uzo + uq] + A[uj, ur, w] * v0
            s = s + A[uj, ur + _U1, w] * v1
            s = s + A[uj, ur + _U2, w] * v2
            s = s + A[uj, ur + _U3, w] * v3
            s = s + A[uj, ur + _U4, w] * v4
            s = s + A[uj, ur + _U5, w] * v5
            s = s + A[uj, ur + _U6, w] * v6
            z[uzo + uq] = s + A[uj, ur + _U7, w] * v7
        r += 8
    if r + 4 <= r_hi:
        e = start + r
        v0 = buf[j, e]
        v1 = buf[j, e + 1]
        v2 = buf[j, e + 2]
        v3 = buf[j, e + 3]
        ur = np.uint64(r)
        for q in range(qn):
            uq = np.uint64(q)
            w = uq0 + uq
            s = z[uzo + uq] + A[uj, ur, w] * v0
            s = s + A[uj, ur + _U1, w] * v1
            s = s + A[uj, ur + _U2, w] * v2
            z[uzo + uq] = s + A[uj, ur + _U3, w] * v3
        r += 4
    if r + 2 <= r_hi:
        e = start + r
        v0 = buf[j, e]
        v1 = buf[j, e + 1]
        ur = np.uint64(r)
        for q in range(qn):
            uq = np.uint64(q)
            w = uq0 + uq
            s = z[uzo + uq] + A[uj, ur, w] * v0
            z[uzo + uq] = s + A[uj, ur + _U1, w] * v1
        r += 2
    if r < r_hi:
        v = buf[j, start + r]
        ur = np.uint64(r)
        for q in range(qn):
            uq = np.uint64(q)
            z[uzo + uq] = z[uzo + uq] + A[uj, ur, uq0 + uq] * v
        r += 1


@numba.njit(inline='always', **_JIT)
def _hidden4(A, j, buf, start, r_lo, r_hi, z, zo, zs, q0, qn):
    """``_hidden`` for four consecutive samples at once (windows starting at
    ``start + k``, units at ``z[zo + k*zs + q]``, k < 4): each row of A is loaded once for
    the four (half the loads per multiply-add), every unit gets exactly ``_hidden``'s
    sequence of operations."""
    uj = np.uint64(j)
    uq0 = np.uint64(q0)
    u0 = np.uint64(zo)
    u1 = np.uint64(zo + zs)
    u2 = np.uint64(zo + 2 * zs)
    u3 = np.uint64(zo + 3 * zs)
    r = r_lo
    while r + 8 <= r_hi:
        e = start + r
        b0 = buf[j, e]
        b1 = buf[j, e + 1]
        b2 = buf[j, e + 2]
        b3 = buf[j, e + 3]
        b4 = buf[j, e + 4]
        b5 = buf[j, e + 5]
        b6 = buf[j, e + 6]
        b7 = buf[j, e + 7]
        b8 = buf[j, e + 8]
        b9 = buf[j, e + 9]
        b10 = buf[j, e + 10]
        ur = np.uint64(r)
        for q in range(qn):
            uq = np.uint64(q)
            w = uq0 + uq
            a = A[uj, ur, w]
            s0 = z[u0 + uq] + a * b0
            s1 = z[u1 + uq] + a * b1
            s2 = z[u2 + uq] + a * b2
            s3 = z[u3 + uq] + a * b3
            a = A[uj, ur + _U1, w]
            s0 = s0 + a * b1
            s1 = s1 + a * b2
            s2 = s2 + a * b3
            s3 = s3 + a * b4
            a = A[uj, ur + _U2, w]
            s0 = s0 + a * b2
            s1 = s1 + a * b3
            s2 = s2 + a * b4
            s3 = s3 + a * b5
            a = A[uj, ur + _U3, w]
            s0 = s0 + a * b3
            s1 = s1 + a * b4
            s2 = s2 + a * b5
            s3 = s3 + a * b6
            a = A[uj, ur + _U4, w]
            s0 = s0 + a * b4
            s1 = s1 + a * b5
            s2 = s2 + a * b6
            s3 = s3 + a * b7
            a = A[uj, ur + _U5, w]
            s0 = s0 + a * b5
            s1 = s1 + a * b6
            s2 = s2 + a * b7
            s3 = s3 + a * b8
            a = A[uj, ur + _U6, w]
            s0 = s0 + a * b6
            s1 = s1 + a * b7
            s2 = s2 + a * b8
            s3 = s3 + a * b9
            a = A[uj, ur + _U7, w]
            z[u0 + uq] = s0 + a * b7
            z[u1 + uq] = s1 + a * b8
            z[u2 + uq] = s2 + a * b9
            z[u3 + uq] = s3 + a * b10
        r += 8
    if r + 4 <= r_hi:
        e = start + r
        b0 = buf[j, e]
        b1 = buf[j, e + 1]
        b2 = buf[j, e + 2]
        b3 = buf[j, e + 3]
        b4 = buf[j, e + 4]
        b5 = buf[j, e + 5]
        b6 = buf[j, e + 6]
        ur = np.uint64(r)
        for q in range(qn):
            uq = np.uint64(q)
            w = uq0 + uq
            a = A[uj, ur, w]
            s0 = z[u0 + uq] + a * b0
            s1 = z[u1 + uq] + a * b1
            s2 = z[u2 + uq] + a * b2
            s3 = z[u3 + uq] + a * b3
            a = A[uj, ur + _U1, w]
            s0 = s0 + a * b1
            s1 = s1 + a * b2
            s2 = s2 + a * b3
            s3 = s3 + a * b4
            a = A[uj, ur + _U2, w]
            s0 = s0 + a * b2
            s1 = s1 + a * b3
            s2 = s2 + a * b4
            s3 = s3 + a * b5
            a = A[uj, ur + _U3, w]
            z[u0 + uq] = s0 + a * b3
            z[u1 + uq] = s1 + a * b4
            z[u2 + uq] = s2 + a * b5
            z[u3 + uq] = s3 + a * b6
        r += 4
    while r < r_hi:
        e = start + r
        b0 = buf[j, e]
        b1 = buf[j, e + 1]
        b2 = buf[j, e + 2]
        b3 = buf[j, e + 3]
        ur = np.uint64(r)
        for q in range(qn):
            uq = np.uint64(q)
            a = A[uj, ur, uq0 + uq]
            z[u0 + uq] = z[u0 + uq] + a * b0
            z[u1 + uq] = z[u1 + uq] + a * b1
            z[u2 + uq] = z[u2 + uq] + a * b2
            z[u3 + uq] = z[u3 + uq] + a * b3
        r += 1


@numba.njit(inline='always', **_JIT)
def _tile4(A, c, j, buf, start, D, z, zs, q0, qn):
    """For D a multiple of 8: z[k*zs + q] = tanh32(c_j + the D rows of four samples'
    windows starting at ``start + k``), the tile q0 .. q0+qn: ``_hidden4``'s operations,
    the biases loaded in its first pass and tanh32 applied in its last (the same numbers
    as copying c, ``_hidden4`` and ``_tanh_range``; measured: the copy of c had cost 13 us
    per sample at K = 8)."""
    uj = np.uint64(j)
    uq0 = np.uint64(q0)
    u0 = np.uint64(0)
    u1 = np.uint64(zs)
    u2 = np.uint64(2 * zs)
    u3 = np.uint64(3 * zs)
    r = 0
    if D == 8:
        e = start + r
        b0 = buf[j, e]
        b1 = buf[j, e + 1]
        b2 = buf[j, e + 2]
        b3 = buf[j, e + 3]
        b4 = buf[j, e + 4]
        b5 = buf[j, e + 5]
        b6 = buf[j, e + 6]
        b7 = buf[j, e + 7]
        b8 = buf[j, e + 8]
        b9 = buf[j, e + 9]
        b10 = buf[j, e + 10]
        ur = np.uint64(r)
        for q in range(qn):
            uq = np.uint64(q)
            w = uq0 + uq
            a = A[uj, ur, w]
            s0 = c[uj, w] + a * b0
            s1 = c[uj, w] + a * b1
            s2 = c[uj, w] + a * b2
            s3 = c[uj, w] + a * b3
            a = A[uj, ur + _U1, w]
            s0 = s0 + a * b1
            s1 = s1 + a * b2
            s2 = s2 + a * b3
            s3 = s3 + a * b4
            a = A[uj, ur + _U2, w]
            s0 = s0 + a * b2
            s1 = s1 + a * b3
            s2 = s2 + a * b4
            s3 = s3 + a * b5
            a = A[uj, ur + _U3, w]
            s0 = s0 + a * b3
            s1 = s1 + a * b4
            s2 = s2 + a * b5
            s3 = s3 + a * b6
            a = A[uj, ur + _U4, w]
            s0 = s0 + a * b4
            s1 = s1 + a * b5
            s2 = s2 + a * b6
            s3 = s3 + a * b7
            a = A[uj, ur + _U5, w]
            s0 = s0 + a * b5
            s1 = s1 + a * b6
            s2 = s2 + a * b7
            s3 = s3 + a * b8
            a = A[uj, ur + _U6, w]
            s0 = s0 + a * b6
            s1 = s1 + a * b7
            s2 = s2 + a * b8
            s3 = s3 + a * b9
            a = A[uj, ur + _U7, w]
            z[u0 + uq] = tanh32(s0 + a * b7)
            z[u1 + uq] = tanh32(s1 + a * b8)
            z[u2 + uq] = tanh32(s2 + a * b9)
            z[u3 + uq] = tanh32(s3 + a * b10)
        return
    e = start + r
    b0 = buf[j, e]
    b1 = buf[j, e + 1]
    b2 = buf[j, e + 2]
    b3 = buf[j, e + 3]
    b4 = buf[j, e + 4]
    b5 = buf[j, e + 5]
    b6 = buf[j, e + 6]
    b7 = buf[j, e + 7]
    b8 = buf[j, e + 8]
    b9 = buf[j, e + 9]
    b10 = buf[j, e + 10]
    ur = np.uint64(r)
    for q in range(qn):
        uq = np.uint64(q)
        w = uq0 + uq
        a = A[uj, ur, w]
        s0 = c[uj, w] + a * b0
        s1 = c[uj, w] + a * b1
        s2 = c[uj, w] + a * b2
        s3 = c[uj, w] + a * b3
        a = A[uj, ur + _U1, w]
        s0 = s0 + a * b1
        s1 = s1 + a * b2
        s2 = s2 + a * b3
        s3 = s3 + a * b4
        a = A[uj, ur + _U2, w]
        s0 = s0 + a * b2
        s1 = s1 + a * b3
        s2 = s2 + a * b4
        s3 = s3 + a * b5
        a = A[uj, ur + _U3, w]
        s0 = s0 + a * b3
        s1 = s1 + a * b4
        s2 = s2 + a * b5
        s3 = s3 + a * b6
        a = A[uj, ur + _U4, w]
        s0 = s0 + a * b4
        s1 = s1 + a * b5
        s2 = s2 + a * b6
        s3 = s3 + a * b7
        a = A[uj, ur + _U5, w]
        s0 = s0 + a * b5
        s1 = s1 + a * b6
        s2 = s2 + a * b7
        s3 = s3 + a * b8
        a = A[uj, ur + _U6, w]
        s0 = s0 + a * b6
        s1 = s1 + a * b7
        s2 = s2 + a * b8
        s3 = s3 + a * b9
        a = A[uj, ur + _U7, w]
        z[u0 + uq] = s0 + a * b7
        z[u1 + uq] = s1 + a * b8
        z[u2 + uq] = s2 + a * b9
        z[u3 + uq] = s3 + a * b10
    r = 8
    while r + 8 < D:
        e = start + r
        b0 = buf[j, e]
        b1 = buf[j, e + 1]
        b2 = buf[j, e + 2]
        b3 = buf[j, e + 3]
        b4 = buf[j, e + 4]
        b5 = buf[j, e + 5]
        b6 = buf[j, e + 6]
        b7 = buf[j, e + 7]
        b8 = buf[j, e + 8]
        b9 = buf[j, e + 9]
        b10 = buf[j, e + 10]
        ur = np.uint64(r)
        for q in range(qn):
            uq = np.uint64(q)
            w = uq0 + uq
            a = A[uj, ur, w]
            s0 = z[u0 + uq] + a * b0
            s1 = z[u1 + uq] + a * b1
            s2 = z[u2 + uq] + a * b2
            s3 = z[u3 + uq] + a * b3
            a = A[uj, ur + _U1, w]
            s0 = s0 + a * b1
            s1 = s1 + a * b2
            s2 = s2 + a * b3
            s3 = s3 + a * b4
            a = A[uj, ur + _U2, w]
            s0 = s0 + a * b2
            s1 = s1 + a * b3
            s2 = s2 + a * b4
            s3 = s3 + a * b5
            a = A[uj, ur + _U3, w]
            s0 = s0 + a * b3
            s1 = s1 + a * b4
            s2 = s2 + a * b5
            s3 = s3 + a * b6
            a = A[uj, ur + _U4, w]
            s0 = s0 + a * b4
            s1 = s1 + a * b5
            s2 = s2 + a * b6
            s3 = s3 + a * b7
            a = A[uj, ur + _U5, w]
            s0 = s0 + a * b5
            s1 = s1 + a * b6
            s2 = s2 + a * b7
            s3 = s3 + a * b8
            a = A[uj, ur + _U6, w]
            s0 = s0 + a * b6
            s1 = s1 + a * b7
            s2 = s2 + a * b8
            s3 = s3 + a * b9
            a = A[uj, ur + _U7, w]
            z[u0 + uq] = s0 + a * b7
            z[u1 + uq] = s1 + a * b8
            z[u2 + uq] = s2 + a * b9
            z[u3 + uq] = s3 + a * b10
        r += 8
    e = start + r
    b0 = buf[j, e]
    b1 = buf[j, e + 1]
    b2 = buf[j, e + 2]
    b3 = buf[j, e + 3]
    b4 = buf[j, e + 4]
    b5 = buf[j, e + 5]
    b6 = buf[j, e + 6]
    b7 = buf[j, e + 7]
    b8 = buf[j, e + 8]
    b9 = buf[j, e + 9]
    b10 = buf[j, e + 10]
    ur = np.uint64(r)
    for q in range(qn):
        uq = np.uint64(q)
        w = uq0 + uq
        a = A[uj, ur, w]
        s0 = z[u0 + uq] + a * b0
        s1 = z[u1 + uq] + a * b1
        s2 = z[u2 + uq] + a * b2
        s3 = z[u3 + uq] + a * b3
        a = A[uj, ur + _U1, w]
        s0 = s0 + a * b1
        s1 = s1 + a * b2
        s2 = s2 + a * b3
        s3 = s3 + a * b4
        a = A[uj, ur + _U2, w]
        s0 = s0 + a * b2
        s1 = s1 + a * b3
        s2 = s2 + a * b4
        s3 = s3 + a * b5
        a = A[uj, ur + _U3, w]
        s0 = s0 + a * b3
        s1 = s1 + a * b4
        s2 = s2 + a * b5
        s3 = s3 + a * b6
        a = A[uj, ur + _U4, w]
        s0 = s0 + a * b4
        s1 = s1 + a * b5
        s2 = s2 + a * b6
        s3 = s3 + a * b7
        a = A[uj, ur + _U5, w]
        s0 = s0 + a * b5
        s1 = s1 + a * b6
        s2 = s2 + a * b7
        s3 = s3 + a * b8
        a = A[uj, ur + _U6, w]
        s0 = s0 + a * b6
        s1 = s1 + a * b7
        s2 = s2 + a * b8
        s3 = s3 + a * b9
        a = A[uj, ur + _U7, w]
        z[u0 + uq] = tanh32(s0 + a * b7)
        z[u1 + uq] = tanh32(s1 + a * b8)
        z[u2 + uq] = tanh32(s2 + a * b9)
        z[u3 + uq] = tanh32(s3 + a * b10)


@numba.njit(inline='always', **_JIT)
def _tile1(A, c, j, buf, start, D, z, zo, q0, qn):
    """``_tile4`` for one sample (D a multiple of 8): z[zo + q] = tanh32(c_j + the D rows
    of the window starting at ``start``) for the units q0 .. q0+qn, ``_hidden``'s
    operations with c loaded in the first pass and tanh32 applied in the last."""
    uj = np.uint64(j)
    uq0 = np.uint64(q0)
    uzo = np.uint64(zo)
    r = 0
    if D == 8:
        e = start + r
        v0 = buf[j, e]
        v1 = buf[j, e + 1]
        v2 = buf[j, e + 2]
        v3 = buf[j, e + 3]
        v4 = buf[j, e + 4]
        v5 = buf[j, e + 5]
        v6 = buf[j, e + 6]
        v7 = buf[j, e + 7]
        ur = np.uint64(r)
        for q in range(qn):
            uq = np.uint64(q)
            w = uq0 + uq
            s = c[uj, w] + A[uj, ur, w] * v0
            s = s + A[uj, ur + _U1, w] * v1
            s = s + A[uj, ur + _U2, w] * v2
            s = s + A[uj, ur + _U3, w] * v3
            s = s + A[uj, ur + _U4, w] * v4
            s = s + A[uj, ur + _U5, w] * v5
            s = s + A[uj, ur + _U6, w] * v6
            z[uzo + uq] = tanh32(s + A[uj, ur + _U7, w] * v7)
        return
    e = start + r
    v0 = buf[j, e]
    v1 = buf[j, e + 1]
    v2 = buf[j, e + 2]
    v3 = buf[j, e + 3]
    v4 = buf[j, e + 4]
    v5 = buf[j, e + 5]
    v6 = buf[j, e + 6]
    v7 = buf[j, e + 7]
    ur = np.uint64(r)
    for q in range(qn):
        uq = np.uint64(q)
        w = uq0 + uq
        s = c[uj, w] + A[uj, ur, w] * v0
        s = s + A[uj, ur + _U1, w] * v1
        s = s + A[uj, ur + _U2, w] * v2
        s = s + A[uj, ur + _U3, w] * v3
        s = s + A[uj, ur + _U4, w] * v4
        s = s + A[uj, ur + _U5, w] * v5
        s = s + A[uj, ur + _U6, w] * v6
        z[uzo + uq] = s + A[uj, ur + _U7, w] * v7
    r = 8
    while r + 8 < D:
        e = start + r
        v0 = buf[j, e]
        v1 = buf[j, e + 1]
        v2 = buf[j, e + 2]
        v3 = buf[j, e + 3]
        v4 = buf[j, e + 4]
        v5 = buf[j, e + 5]
        v6 = buf[j, e + 6]
        v7 = buf[j, e + 7]
        ur = np.uint64(r)
        for q in range(qn):
            uq = np.uint64(q)
            w = uq0 + uq
            s = z[uzo + uq] + A[uj, ur, w] * v0
            s = s + A[uj, ur + _U1, w] * v1
            s = s + A[uj, ur + _U2, w] * v2
            s = s + A[uj, ur + _U3, w] * v3
            s = s + A[uj, ur + _U4, w] * v4
            s = s + A[uj, ur + _U5, w] * v5
            s = s + A[uj, ur + _U6, w] * v6
            z[uzo + uq] = s + A[uj, ur + _U7, w] * v7
        r += 8
    e = start + r
    v0 = buf[j, e]
    v1 = buf[j, e + 1]
    v2 = buf[j, e + 2]
    v3 = buf[j, e + 3]
    v4 = buf[j, e + 4]
    v5 = buf[j, e + 5]
    v6 = buf[j, e + 6]
    v7 = buf[j, e + 7]
    ur = np.uint64(r)
    for q in range(qn):
        uq = np.uint64(q)
        w = uq0 + uq
        s = z[uzo + uq] + A[uj, ur, w] * v0
        s = s + A[uj, ur + _U1, w] * v1
        s = s + A[uj, ur + _U2, w] * v2
        s = s + A[uj, ur + _U3, w] * v3
        s = s + A[uj, ur + _U4, w] * v4
        s = s + A[uj, ur + _U5, w] * v5
        s = s + A[uj, ur + _U6, w] * v6
        z[uzo + uq] = tanh32(s + A[uj, ur + _U7, w] * v7)


@numba.njit(inline='always', **_JIT)
def _copy32(c, j, co, z, zo, n):
    """z[zo:zo + n] = c[j, co:co + n] (unsigned indices: vectorized)."""
    uj = np.uint64(j)
    uc = np.uint64(co)
    uz = np.uint64(zo)
    for q in range(n):
        uq = np.uint64(q)
        z[uz + uq] = c[uj, uc + uq]


@numba.njit(inline='always', **_JIT)
def _tanh_range(z, zo, n):
    """z[zo:zo + n] = tanh32(z[zo:zo + n]) in place."""
    uzo = np.uint64(zo)
    for q in range(n):
        uq = uzo + np.uint64(q)
        z[uq] = tanh32(z[uq])


@numba.njit(fastmath={'reassoc', 'contract'}, **_JIT)
def _dotf(w2, j, wo, z, zo, n):
    """sum_h w2[j, wo + h] z[zo + h] for h < n (float32), summed in the order LLVM
    vectorizes it (reassociation is allowed in this function only; it is compiled once, so
    every caller gets the same order for the same n: measured 11.8 -> 4.1 us per sample
    for the K = 8 output layer, against eight scalar partial sums)."""
    a = np.float32(0.0)
    uj = np.uint64(j)
    uw = np.uint64(wo)
    uz = np.uint64(zo)
    for h in range(n):
        uh = np.uint64(h)
        a += w2[uj, uw + uh] * z[uz + uh]
    return a


@numba.njit(inline='always', **_JIT)
def _out_acc(w2, j, i, H, z, zo):
    """Output i's share of input j: the tiles of _QT of i's H hidden units (at z[zo:]),
    each a ``_dotf``, summed in order (float32)."""
    acc = np.float32(0.0)
    h0 = 0
    while h0 < H:
        qn = min(_QT, H - h0)
        acc += _dotf(w2, j, i * H + h0, z, zo + h0, qn)
        h0 += qn
    return acc


@numba.njit(inline='always', **_JIT)
def _decnet_push(buf, pos, y, off, N, D, inv_scale):
    """Append y[:, off:off+N] / scale (float32) to the history; returns the frame's first
    index (the buffer keeps D - 1 past samples)."""
    K, HB = buf.shape
    ix = pos[0]
    if ix + N > HB:
        for ch in range(K):
            for j in range(D - 1):
                buf[ch, j] = buf[ch, ix - (D - 1) + j]
        ix = D - 1
    for ch in range(K):
        for n in range(N):
            buf[ch, ix + n] = np.float32(y[ch, off + n] * inv_scale)
    pos[0] = ix + N
    return ix


@numba.njit(fastmath={'contract'}, **_JIT)
def _decnet_batch(A, c, w2, b_out, buf, pos, y, u, off, N, inv_scale, scale, zt, pacc):
    """The DecNet over a whole frame (see ``decnet_forward``): for every input j, output
    i and tile of _QT of i's hidden units, every sample of the frame, four at a time
    (``_tile4``, or ``_hidden4`` where D is not a multiple of 8; the tile's rows of A stay
    in cache over the frame), ``tanh32`` and the tile's ``_dotf``: bit for bit the
    per-sample kernel's numbers. ``zt`` (4*_QT,), ``pacc`` (N,) float32 scratch."""
    K, D, KH = A.shape
    H = KH // K
    ix = _decnet_push(buf, pos, y, off, N, D, inv_scale)
    for i in range(K):
        for n in range(N):
            u[i, off + n] = 0.0
    for j in range(K):
        for i in range(K):
            for n in range(N):
                pacc[n] = 0.0
            h0 = 0
            while h0 < H:
                qn = min(_QT, H - h0)
                q0 = i * H + h0
                n = 0
                while n < N:
                    g = min(4, N - n)
                    start = ix + n - (D - 1)
                    if g == 4 and D % 8 == 0:
                        _tile4(A, c, j, buf, start, D, zt, _QT, q0, qn)
                    else:
                        for k in range(g):
                            _copy32(c, j, q0, zt, k * _QT, qn)
                        if g == 4:
                            _hidden4(A, j, buf, start, 0, D, zt, 0, _QT, q0, qn)
                        else:
                            for k in range(g):
                                _hidden(A, j, buf, start + k, 0, D, zt, k * _QT, q0, qn)
                        for k in range(g):
                            _tanh_range(zt, k * _QT, qn)
                    for k in range(g):
                        pacc[n + k] += _dotf(w2, j, q0, zt, k * _QT, qn)
                    n += g
                h0 += qn
            for n in range(N):
                u[i, off + n] += pacc[n]
    for i in range(K):
        for n in range(N):
            u[i, off + n] = scale * (b_out[i] + u[i, off + n])


@numba.njit(fastmath={'contract'}, **_JIT)
def _decnet_frame(A, c, w2, b_out, buf, pos, y, u, off, N, inv_scale, scale, z):
    """The per-sample DecNet kernel (see ``decnet_forward``); ``z`` (K*H,) float32
    scratch. For every sample and input j: z = c_j, the D rows of A[j] in memory order
    (``_hidden``, eight rows per pass over the K*H units contiguous in memory), tanh32,
    the output tiles' ``_dotf``: the batched kernel's operations in the same order, so the
    same bits.

    Compiled with FMA contraction only (no reassociation but in ``_dotf``), so the result
    does not depend on how LLVM vectorizes or inlines it. (A variant that computed the
    history's part of the next 8 samples at once, reading A once per 8 samples, measured
    slower at K = 8: 117 against 96 us per sample.)"""
    K, D, KH = A.shape
    H = KH // K
    ix = _decnet_push(buf, pos, y, off, N, D, inv_scale)
    for n in range(N):
        end = ix + n
        for i in range(K):
            u[i, off + n] = 0.0
        for j in range(K):
            if D % 8 == 0:
                _tile1(A, c, j, buf, end - (D - 1), D, z, 0, 0, KH)
            else:
                _copy32(c, j, 0, z, 0, KH)
                _hidden(A, j, buf, end - (D - 1), 0, D, z, 0, 0, KH)
                _tanh_range(z, 0, KH)
            for i in range(K):
                u[i, off + n] += _out_acc(w2, j, i, H, z, i * H)
        for i in range(K):
            u[i, off + n] = scale * (b_out[i] + u[i, off + n])


@numba.njit(**_JIT)
def decnet_forward(A, c, w2, b_out, buf, pos, y, u, off, N, inv_scale, scale):
    """DecNet, sample by sample (float32): for every sample n of y[:, off:off+N]
      z_j = c_j + sum_r A[j, r] y_j(n - (D-1) + r) / scale   (K*H hidden pre-activations
                                                 / 2, summed over r = 0 .. D-1 in order)
      u_i(n) = scale * (b_out_i + sum_j w2[j, i*H:(i+1)*H] . tanh(z_j[i*H:(i+1)*H]))
    with the sigmoid's halvings folded into A, c, w2 and b_out by DecNetInference
    (``A[j, r]`` multiplies y_j(n - (D-1) + r), the oldest sample first;
    ``w2[j, i*H + h]`` = W2[i, j, h] / 2). ``buf`` (K, HB) float32 holds the scaled input
    history (D - 1 past samples), ``pos[0]`` its write position."""
    z = np.empty(A.shape[2], dtype=np.float32)
    _decnet_frame(A, c, w2, b_out, buf, pos, y, u, off, N, inv_scale, scale, z)


@numba.njit(**_JIT)
def decnet_batch(A, c, w2, b_out, buf, pos, y, u, off, N, inv_scale, scale):
    """DecNet over a frame at once: the numbers of ``decnet_forward``, bit for bit, with
    each tile of A read once per frame."""
    zt = np.zeros(4 * _QT, dtype=np.float32)
    pacc = np.zeros(max(N, 1), dtype=np.float32)
    _decnet_batch(A, c, w2, b_out, buf, pos, y, u, off, N, inv_scale, scale, zt, pacc)


@numba.njit(**_JIT)
def decnet_closed_loop(W, xb, fb, pos, S_hat, mu, leak, eps, normalized, dc, power, adapt,
                       A, c, w2, b_out, nbuf, npos, inv_scale, scale,
                       S, ub, upos, sk, spar, ik, ipar, x, d, eta, frame, u_out, e_out):
    """Fused closed loop of DecNet-LMS (frames below the batched-inference size): the
    same ``_decnet_frame`` as ``decnet_forward``, so it equals the frame loop bit for
    bit. ``ik`` != 0: the network's output passes the inverse of the curve ``(ik, ipar)``
    before it plays (``speaker_inverse_frame``, as the frame loop has it)."""
    K = S.shape[0]
    total = x.shape[1]
    y_w = np.empty((K, total))
    y = np.empty((K, total))
    v = np.empty((K, total if sk != 0 else 0))
    z = np.empty(A.shape[2], dtype=np.float32)
    b0 = 0
    while b0 < total:
        N = min(frame, total - b0)
        fx_drive(W, xb, pos, x, y_w, b0, N)
        _decnet_frame(A, c, w2, b_out, nbuf, npos, y_w, u_out, b0, N, inv_scale, scale, z)
        if ik != 0:
            speaker_inverse_frame(ik, ipar, u_out, u_out, b0, N)
        _plant_and_adapt(W, xb, fb, pos, S_hat, mu, leak, eps, normalized, dc, power, adapt,
                         S, ub, upos, sk, spar, v, u_out, y, d, eta, e_out, b0, N)
        b0 += N


@numba.njit(**_JIT)
def fir_decoupled_closed_loop(W, xb, fb, pos, S_hat, mu, leak, eps, normalized, dc, power,
                              adapt, G, gbuf, gpos, S, ub, upos, sk, spar, ik, ipar, x, d, eta,
                              frame, u_out, e_out):
    """Fused closed loop of LMS + a linear FIR decoupler (inverse FxLMS); ``ik`` != 0: its
    output passes the inverse of the curve ``(ik, ipar)`` before it plays."""
    K = S.shape[0]
    total = x.shape[1]
    y_w = np.empty((K, total))
    y = np.empty((K, total))
    v = np.empty((K, total if sk != 0 else 0))
    b0 = 0
    while b0 < total:
        N = min(frame, total - b0)
        fx_drive(W, xb, pos, x, y_w, b0, N)
        fir_stream(G, gbuf, gpos, y_w, u_out, b0, N)
        if ik != 0:
            speaker_inverse_frame(ik, ipar, u_out, u_out, b0, N)
        _plant_and_adapt(W, xb, fb, pos, S_hat, mu, leak, eps, normalized, dc, power, adapt,
                         S, ub, upos, sk, spar, v, u_out, y, d, eta, e_out, b0, N)
        b0 += N


@numba.njit(**_JIT)
def sos_filter(sos, zi, x, y):
    """Cascade of biquads, transposed direct form II (as scipy.signal.sosfilt): ``sos``
    (S, 6) rows b0 b1 b2 a0 a1 a2 with a0 = 1, state ``zi`` (S, R, 2) updated in place,
    x and y (R, n)."""
    S = sos.shape[0]
    R, n = x.shape
    for r in range(R):
        for i in range(n):
            v = x[r, i]
            for k in range(S):
                out = sos[k, 0] * v + zi[k, r, 0]
                zi[k, r, 0] = sos[k, 1] * v - sos[k, 4] * out + zi[k, r, 1]
                zi[k, r, 1] = sos[k, 2] * v - sos[k, 5] * out
                v = out
            y[r, i] = v


@numba.njit(inline='always', **_JIT)
def _axpy_row(dst, row, off, g, src, srow, start, n):
    """dst[row, off + k] += g * src[srow, start + k] for k < n (forward, unsigned)."""
    ur, uo, us, u_s = np.uint64(row), np.uint64(off), np.uint64(srow), np.uint64(start)
    for k in range(n):
        uk = np.uint64(k)
        dst[ur, uo + uk] += g * src[us, u_s + uk]


@numba.njit(inline='always', **_JIT)
def _reversed(sig):
    """The signals reversed in time: a lagged window read forward."""
    S, W = sig.shape
    rev = np.empty((S, W))
    for c in range(S):
        for j in range(W):
            rev[c, j] = sig[c, W - 1 - j]
    return rev


@numba.njit(**_JIT)
def lagged_correlate(sig, B, lens, offs, w, E, Rn, C, ee):
    """One block of the identification's correlations (``estimator.JointLS``), in place.

    ``sig`` (S, H + B): each signal's history, then the block's B samples; the regressor
    of sample t holds signal d at lags 0 .. lens[d]-1 in the columns offs[d] + k. With the
    rows' weights ``w`` (B,), adds to the (already decayed) accumulators

        Rn[c, (d, k)] += w_t s_c(t) s_d(t - k)      (the lag-0 correlations, (S, M))
        C[q, (d, k)]  += w_t e_q(t) s_d(t - k)      (A'e, (K, M); skipped when E has no
        ee[q]         += w_t e_q(t)^2                rows: a lost block)"""
    S, W = sig.shape
    H = W - B
    K = E.shape[0]
    rev = _reversed(sig)  # s_d(t - k) = rev[d, W - 1 - t + k]
    for b in range(B):
        t = H + b
        wb = w[b]
        for c in range(S):
            v = wb * sig[c, t]
            for d in range(S):
                _axpy_row(Rn, c, offs[d], v, rev, d, W - 1 - t, lens[d])
        for q in range(K):
            v = wb * E[q, b]
            for d in range(S):
                _axpy_row(C, q, offs[d], v, rev, d, W - 1 - t, lens[d])
            ee[q] += v * E[q, b]


@numba.njit(fastmath={'reassoc', 'contract'}, **_JIT)
def _dot_rows(a, ra, oa, b, rb, ob, n):
    """sum_k a[ra, oa + k] * b[rb, ob + k] for k < n (forward, summed as LLVM vectorizes
    it; fast-math inside this function only)."""
    acc = 0.0
    u1, u2, u3, u4 = np.uint64(ra), np.uint64(oa), np.uint64(rb), np.uint64(ob)
    for k in range(n):
        uk = np.uint64(k)
        acc += a[u1, u2 + uk] * b[u3, u4 + uk]
    return acc


@numba.njit(**_JIT)
def lagged_apply(sig, B, lens, offs, theta, out):
    """out[q, b] = sum_(d, k) theta[q, offs[d] + k] s_d(t_b - k): the block's regressor
    rows (``sig`` as in :func:`lagged_correlate`) times a model theta (Q, M)."""
    S, W = sig.shape
    H = W - B
    rev = _reversed(sig)
    for q in range(theta.shape[0]):
        for b in range(B):
            t = H + b
            acc = 0.0
            for d in range(S):
                acc += _dot_rows(theta, q, offs[d], rev, d, W - 1 - t, lens[d])
            out[q, b] = acc


@numba.njit(**_JIT)
def lagged_gram(Rn, sig, sig0, lam, decay0, lens, offs, G):
    """G = A'A of delay-line regressors from the signals' lagged correlations (the
    identification's normal equations, ``estimator.JointLS``), into ``G`` (M, M).

    The regressor holds S signals, signal c at lags 0 .. lens[c]-1 in the columns
    offs[c] .. offs[c]+lens[c]-1. With R_c(t)[s] = sum_m<=t lam^(t-m) a_m[offs[c]] a_m[s]
    (a_m the row of sample m, since the estimate started at sample s0):

        G[(c, i), (d, j)] = R_c(n - i)[offs[d] + j - i]   for j >= i
                          = R_d(n - j)[offs[c] + i - j]   for j < i,

    and R_c(n - i) = lam^-i (R_c(n) - sum_q<i lam^q a_(n-q)[offs[c]] a_(n-q)
    + decay0 sum_q<i lam^q a_(s0-q)[offs[c]] a_(s0-q)) (decay0 = lam^(n-s0)). ``Rn``
    (S, M): R_c(n) in row c; ``sig``, ``sig0`` (S, H): each signal's newest H samples, and
    the H before the start, H >= 2 (max(lens) - 1)."""
    S, M = Rn.shape
    H = sig.shape[1]
    T = 0
    for c in range(S):
        T = max(T, lens[c] - 1)
    U = np.empty((S, T + 1, M))
    acc = np.empty((1, M))
    rev, rev0 = _reversed(sig), _reversed(sig0)  # s(t - k) = rev[H - 1 - t + k]
    for c in range(S):
        for m in range(M):
            U[c, 0, m] = Rn[c, m]
            acc[0, m] = 0.0
        w = 1.0
        scale = 1.0
        for i in range(1, lens[c]):
            t = H - i  # sample n - q, q = i - 1
            a = w * sig[c, t]
            b = -decay0 * w * sig0[c, t]
            w *= lam
            scale /= lam
            for d in range(S):
                _axpy_row(acc, 0, offs[d], a, rev, d, H - 1 - t, lens[d])
                _axpy_row(acc, 0, offs[d], b, rev0, d, H - 1 - t, lens[d])
            for m in range(M):
                U[c, i, m] = scale * (Rn[c, m] - acc[0, m])
    for c in range(S):
        for i in range(lens[c]):
            r = offs[c] + i
            for d in range(S):
                for j in range(lens[d]):
                    if j >= i:
                        G[r, offs[d] + j] = U[c, i, offs[d] + j - i]
                    else:
                        G[r, offs[d] + j] = U[d, j, offs[c] + i - j]
