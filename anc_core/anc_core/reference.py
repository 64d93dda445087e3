"""Straightforward per-sample numpy implementations, for tests and benchmarks only.

These are the textbook loops the compiled kernels are checked against (CFxLMS: max abs
difference below 1e-9; the float32 DecNet: to float32 rounding) and timed beside in
``make bench``.
"""

from __future__ import annotations

import numpy as np


def cfxlms_numpy(P: np.ndarray, S: np.ndarray, S_hat: np.ndarray, x: np.ndarray,
                 eta: np.ndarray, L: int, mu: float, decentralized: bool = False,
                 frame: int = 1, leakage: float = 0.0):
    """Closed-loop (C/DC)FxLMS, one reference: returns (e, u), each (K, n).

    ``leakage`` (absolute step only): w <- (1 - mu leakage) w - mu e xf, per sample.

    ``frame`` > 1 freezes the weights over each frame for the drive (the contract of
    ``Controller.drive``) while the updates still run per sample.
    """
    K, Ls = S.shape[0], S.shape[2]
    Lp = P.shape[-1]
    P = P.reshape(K, Lp)
    n = x.shape[-1]
    x = x.reshape(-1)
    W = np.zeros((K, L))
    W_drive = W.copy()
    xh = np.zeros(max(L, Lp, Ls))  # x(n), x(n-1), ...
    uh = np.zeros((K, Ls))  # u_l(n), u_l(n-1), ...
    xfh = np.zeros((K, K, L))  # xf_kl(n), xf_kl(n-1), ...
    e = np.zeros((K, n))
    u = np.zeros((K, n))
    mask = np.eye(K) if decentralized else np.ones((K, K))
    for i in range(n):
        if i % frame == 0:
            W_drive = W.copy()
        xh[1:] = xh[:-1]
        xh[0] = x[i]
        ui = W_drive @ xh[:L]
        uh[:, 1:] = uh[:, :-1]
        uh[:, 0] = ui
        d = P @ xh[:Lp]
        y = np.einsum('klj,lj->k', S, uh)
        e[:, i] = d + y + eta[:, i]
        u[:, i] = ui
        xfh[:, :, 1:] = xfh[:, :, :-1]
        xfh[:, :, 0] = S_hat @ xh[:Ls]
        W = (1.0 - mu * leakage) * W - mu * np.einsum('k,kl,kli->li', e[:, i], mask, xfh)
    return e, u


def decnet_numpy(A: np.ndarray, c: np.ndarray, B: np.ndarray, b_out: np.ndarray,
                 scale: float, y_w: np.ndarray) -> np.ndarray:
    """DecNet sample by sample in plain numpy: returns u (K, n) for y_w (K, n), from zero
    history.

    The matrices are a :class:`anc_core.decnet.infer.DecNetInference`'s (``net.A, net.c,
    net.B, net.b_out, net.scale``), the sigmoid written as 0.5 tanh(z / 2) + 0.5 with the
    halvings folded into them. For every sample n and input channel j: the last D samples
    of y_j / scale (oldest first) times A[j] (D, K*H) plus c[j], tanh, times B[j]
    (K*H, K); summed over j, plus b_out, times scale. No batching over time: one
    (D,) x (D, K*H) and one (K*H,) x (K*H, K) float32 product per channel and sample (the
    room DecNet, K=2 D=32 H=512: 65 536 MAC and 2048 tanh per sample).
    """
    K, D, _ = A.shape
    y_w = np.asarray(y_w, dtype=np.float64)
    n = y_w.shape[1]
    hist = np.zeros((K, D - 1 + n), dtype=np.float32)
    hist[:, D - 1:] = (y_w * (1.0 / scale)).astype(np.float32)
    u = np.empty((K, n))
    for i in range(n):
        acc = b_out.copy()
        for j in range(K):
            z = hist[j, i:i + D] @ A[j]
            z += c[j]
            np.tanh(z, out=z)
            acc += z @ B[j]
        u[:, i] = acc
    u *= scale
    return u


# -- the nonlinear-ANC baselines (anc_core.controllers.nonlinear) ---------------------------
# Closed loops with one reference, the loudspeakers' curve ``loudspeaker`` (a resolved
# anc_core.loudspeaker.Loudspeaker; None = linear) in front of the secondary paths S, no
# leakage. ``normalized``: the step of speaker l is mu / (eps avg_l + p_l), p_l the squared
# norm of every regressor that enters its update and avg_l its long-term level, as
# kernels.fx_adapt has it; else mu is absolute. ``frame`` as in cfxlms_numpy.


def _nlms_steps(mu: float, p: np.ndarray, avg: np.ndarray, L: int, eps: float) -> np.ndarray:
    """The normalized steps (K,) from the regressors' powers p (K,); avg (K,), their level,
    rises over about 8 L samples and falls over about 4096 L (updated in place)."""
    avg += np.where(p > avg, (p - avg) / (8.0 * L), (p - avg) / (4096.0 * L))
    den = eps * avg + p
    return np.where(den > 0, mu / np.where(den > 0, den, 1.0), 0.0)


def _played(loudspeaker, u: np.ndarray) -> np.ndarray:
    return u if loudspeaker is None else loudspeaker.apply(u)


def thf_fxlms_numpy(P, S, S_hat, x, eta, L: int, mu: float, beta: float = 0.0,
                    loudspeaker=None, frame: int = 1, normalized: bool = False,
                    eps: float = 1e-3):
    """Closed-loop tangential hyperbolic FxLMS: returns (e, u), each (K, n).

    u_l(n) = w_l^T x(n); every speaker plays v_l = c f(u_l / c); the update is
    w_l <- w_l - mu_l g_l(n) sum_k e_k(n) xf_kl(n), xf_kl = S_hat[k, l] * x, with
    g_l(n) = 1 - tanh(beta u_l(n))^2, the slope of the model alpha tanh(beta u) at u_l(n)
    over its slope at 0 (beta = 0: c_fxlms).
    """
    K, Ls, Lh = S.shape[0], S.shape[2], S_hat.shape[2]
    Lp = P.shape[-1]
    P = P.reshape(K, Lp)
    n = x.shape[-1]
    x = x.reshape(-1)
    W = np.zeros((K, L))
    W_drive = W.copy()
    xh = np.zeros(max(L, Lp, Lh))  # x(n), x(n-1), ...
    vh = np.zeros((K, Ls))  # v_l(n), v_l(n-1), ...: what the loudspeakers played
    xfh = np.zeros((K, K, L))  # xf_kl(n), xf_kl(n-1), ...
    avg = np.zeros(K)
    e = np.zeros((K, n))
    u = np.zeros((K, n))
    for i in range(n):
        if i % frame == 0:
            W_drive = W.copy()
        xh[1:] = xh[:-1]
        xh[0] = x[i]
        ui = W_drive @ xh[:L]
        vh[:, 1:] = vh[:, :-1]
        vh[:, 0] = _played(loudspeaker, ui)
        e[:, i] = P @ xh[:Lp] + np.einsum('klj,lj->k', S, vh) + eta[:, i]
        u[:, i] = ui
        xfh[:, :, 1:] = xfh[:, :, :-1]
        xfh[:, :, 0] = S_hat @ xh[:Lh]
        m = (_nlms_steps(mu, np.sum(xfh ** 2, axis=(0, 2)), avg, L, eps) if normalized
             else np.full(K, mu))
        g = 1.0 - np.tanh(beta * ui) ** 2
        W = W - (m * g)[:, None] * np.einsum('k,kli->li', e[:, i], xfh)
    return e, u


def flann_fxlms_numpy(P, S, S_hat, x, eta, L: int, mu: float, order: int = 2,
                      s: float = 1.0, spread: float = 3.0, loudspeaker=None, frame: int = 1,
                      normalized: bool = False, eps: float = 1e-3):
    """Closed-loop functional-link (trigonometric, order ``order``) filtered-s LMS: returns
    (e, u), each (K, n).

    The reference x(n) is expanded to the channels z(n) = [x, s sin(w x), s cos(w x),
    s sin(2 w x), s cos(2 w x), ..] with w = pi / (spread s); u_l(n) = sum_c w_lc^T z_c(n);
    the update is w_lc <- w_lc - mu_l sum_k e_k(n) zf_klc(n), zf_klc = S_hat[k, l] * z_c.
    """
    K, Ls, Lh = S.shape[0], S.shape[2], S_hat.shape[2]
    Lp = P.shape[-1]
    P = P.reshape(K, Lp)
    n = x.shape[-1]
    x = x.reshape(-1)
    C = 2 * order + 1
    w = np.pi / (spread * s)
    W = np.zeros((K, C, L))
    W_drive = W.copy()
    xh = np.zeros(Lp)
    zh = np.zeros((C, max(L, Lh)))  # z_c(n), z_c(n-1), ...
    vh = np.zeros((K, Ls))
    zfh = np.zeros((K, K, C, L))  # zf_klc(n), zf_klc(n-1), ...
    avg = np.zeros(K)
    e = np.zeros((K, n))
    u = np.zeros((K, n))
    for i in range(n):
        if i % frame == 0:
            W_drive = W.copy()
        xh[1:] = xh[:-1]
        xh[0] = x[i]
        z = [x[i]]
        for p in range(1, order + 1):
            z += [s * np.sin((p * w) * x[i]), s * np.cos((p * w) * x[i])]
        zh[:, 1:] = zh[:, :-1]
        zh[:, 0] = z
        ui = np.einsum('lci,ci->l', W_drive, zh[:, :L])
        vh[:, 1:] = vh[:, :-1]
        vh[:, 0] = _played(loudspeaker, ui)
        e[:, i] = P @ xh + np.einsum('klj,lj->k', S, vh) + eta[:, i]
        u[:, i] = ui
        zfh[..., 1:] = zfh[..., :-1]
        zfh[..., 0] = np.einsum('klj,cj->klc', S_hat, zh[:, :Lh])
        m = (_nlms_steps(mu, np.sum(zfh ** 2, axis=(0, 2, 3)), avg, L, eps) if normalized
             else np.full(K, mu))
        W = W - m[:, None, None] * np.einsum('k,klci->lci', e[:, i], zfh)
    return e, u


def vfxlms_numpy(P, S, S_hat, x, eta, L: int, mu: float, M: int = 10, s: float = 1.0,
                 loudspeaker=None, frame: int = 1, normalized: bool = False,
                 eps: float = 1e-3):
    """Closed-loop second-order Volterra FxLMS of memory M: returns (e, u), each (K, n).

    u_l(n) = w_l^T x(n) + sum_{m < M} sum_{i < M} h_l(m, i) x(n-i) x(n-i-m) / s: the
    quadratic kernel over the products q_m(n) = x(n) x(n-m) / s, h_l(m, i) weighting
    q_m(n - i). The update, for every term through S_hat: w_l <- w_l - mu_l sum_k e_k(n)
    xf_kl(n) and h_l(m, .) <- h_l(m, .) - mu_l sum_k e_k(n) qf_klm(n), xf_kl = S_hat[k, l]
    * x, qf_klm = S_hat[k, l] * q_m; one step per speaker from the power of both.
    """
    K, Ls, Lh = S.shape[0], S.shape[2], S_hat.shape[2]
    Lp = P.shape[-1]
    P = P.reshape(K, Lp)
    n = x.shape[-1]
    x = x.reshape(-1)
    Wl = np.zeros((K, L))
    H = np.zeros((K, M, M))  # H[l, m, i] = h_l(m, i)
    Wl_drive, H_drive = Wl.copy(), H.copy()
    xh = np.zeros(max(L, Lp, Lh, M))  # x(n), x(n-1), ...
    qh = np.zeros((M, max(M, Lh)))  # q_m(n), q_m(n-1), ...
    vh = np.zeros((K, Ls))
    xfh = np.zeros((K, K, L))
    qfh = np.zeros((K, K, M, M))  # qf_klm(n), qf_klm(n-1), ...
    avg = np.zeros(K)
    e = np.zeros((K, n))
    u = np.zeros((K, n))
    for i in range(n):
        if i % frame == 0:
            Wl_drive, H_drive = Wl.copy(), H.copy()
        xh[1:] = xh[:-1]
        xh[0] = x[i]
        qh[:, 1:] = qh[:, :-1]
        qh[:, 0] = xh[0] * xh[:M] / s
        ui = Wl_drive @ xh[:L] + np.einsum('lmi,mi->l', H_drive, qh[:, :M])
        vh[:, 1:] = vh[:, :-1]
        vh[:, 0] = _played(loudspeaker, ui)
        e[:, i] = P @ xh[:Lp] + np.einsum('klj,lj->k', S, vh) + eta[:, i]
        u[:, i] = ui
        xfh[..., 1:] = xfh[..., :-1]
        xfh[..., 0] = S_hat @ xh[:Lh]
        qfh[..., 1:] = qfh[..., :-1]
        qfh[..., 0] = np.einsum('klj,mj->klm', S_hat, qh[:, :Lh])
        p = np.sum(xfh ** 2, axis=(0, 2)) + np.sum(qfh ** 2, axis=(0, 2, 3))
        m = _nlms_steps(mu, p, avg, L, eps) if normalized else np.full(K, mu)
        Wl = Wl - m[:, None] * np.einsum('k,kli->li', e[:, i], xfh)
        H = H - m[:, None, None] * np.einsum('k,klmi->lmi', e[:, i], qfh)
    return e, u


def decoupled_fxlms_numpy(P, S, H, G, x, eta, L: int, mu: float, decentralized: bool = False,
                          frame: int = 1):
    """Closed-loop decoupled FxLMS through the decoupled plant G, one reference, absolute
    step: returns (e, u), each (K, n).

    y_w(n) = W x(n) (K filters of L taps), u = H * y_w (the decoupler, an FIR (K, K, D)),
    e = P * x + S * u + eta; the update filters the reference through G (K, K, Lg):
    w_j <- w_j - mu sum_k e_k(n) xg_kj(n), xg_kj = G[k, j] * x (k = j only when
    ``decentralized``). ``frame`` as in :func:`cfxlms_numpy`."""
    K, Ls, D, Lg = S.shape[0], S.shape[2], H.shape[2], G.shape[2]
    Lp = P.shape[-1]
    P = P.reshape(K, Lp)
    n = x.shape[-1]
    x = x.reshape(-1)
    W = np.zeros((K, L))
    W_drive = W.copy()
    xh = np.zeros(max(L, Lp, Lg))
    yh = np.zeros((K, D))  # y_w(n), y_w(n-1), ...
    uh = np.zeros((K, Ls))
    xgh = np.zeros((K, K, L))
    mask = np.eye(K) if decentralized else np.ones((K, K))
    e = np.zeros((K, n))
    u = np.zeros((K, n))
    for i in range(n):
        if i % frame == 0:
            W_drive = W.copy()
        xh[1:] = xh[:-1]
        xh[0] = x[i]
        yh[:, 1:] = yh[:, :-1]
        yh[:, 0] = W_drive @ xh[:L]
        ui = np.einsum('ljm,jm->l', H, yh)
        uh[:, 1:] = uh[:, :-1]
        uh[:, 0] = ui
        e[:, i] = P @ xh[:Lp] + np.einsum('klj,lj->k', S, uh) + eta[:, i]
        u[:, i] = ui
        xgh[..., 1:] = xgh[..., :-1]
        xgh[..., 0] = G @ xh[:Lg]
        W = W - mu * np.einsum('k,kj,kji->ji', e[:, i], mask, xgh)
    return e, u
