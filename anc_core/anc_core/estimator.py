"""The joint least-squares estimator of the self-calibration (:mod:`anc_core.identify`):
the secondary paths S and the primary paths P of K microphones at once, from the
reference x, the drives u and the error e, exponentially weighted, solved off the frame
path on a thread of its own (its work in compiled kernels that hold no GIL)."""

from __future__ import annotations

import concurrent.futures
import os
from typing import NamedTuple

import numpy as np


def lagged(hist: np.ndarray, new: np.ndarray, L: int) -> np.ndarray:
    """Regressor rows of a block: (C, L-1) history and (C, B) new samples -> (B, C*L),
    column c*L + j = signal c at lag j."""
    B = new.shape[1]
    # time-reversed, so that row i's lags 0..L-1 are L consecutive samples of it
    rev = np.ascontiguousarray(np.concatenate([hist, new], axis=1)[:, ::-1])
    s0, s1 = rev.strides
    w = np.lib.stride_tricks.as_strided(rev, (B, rev.shape[0], L), (s1, s0, s1),
                                        writeable=False)  # w[r, c, j] = rev[c, r + j]
    return w[::-1].reshape(B, -1)


class JointLS:
    """Exponentially weighted least squares of e on [u lags 0..Ls-1, x lags 0..Lp-1],
    all microphones at once (they share the regressor). ``forget`` per sample: the
    equation of sample m weighs forget ** (samples since m), lost samples counted (the
    memory is one of time).

    The normal equations are not formed sample by sample (M^2 / 2 multiply-adds each):
    the regressor is a set of delay lines, so every entry of G = A'A is a lagged
    correlation of two signals at an earlier time,

        G[(c, i), (d, j)] = R_cd[j - i](n - i)   (j >= i; the other half by symmetry),

    R_cd[k](t) = sum_m<=t forget^(t-m) s_c(m) s_d(m-k). A block adds to the correlations
    of its newest sample only, M (K + R + K) multiply-adds per sample, in one kernel; a
    solve unwinds the last max(Ls, Lp) - 1 samples from them and gathers G, O(M^2), on the
    solve thread, in one kernel that holds no GIL (:mod:`anc_core.kernels`). A change of
    ``forget`` or a lost block (its rows leave G, its time still counts) folds the
    equations so far into a base matrix (on the solve thread), and the correlations start
    again from there."""

    def __init__(self, K: int, R: int, Ls: int, Lp: int, forget: float = 1.0):
        self.K, self.R, self.Ls, self.Lp = K, R, Ls, Lp
        self.M = K * Ls + R * Lp
        self._forget = float(forget)
        # each signal (the drives, then the references): its lag-0 column and its length
        self._lag0 = np.concatenate([np.arange(K) * Ls, K * Ls + np.arange(R) * Lp])
        self._lens = np.concatenate([np.full(K, Ls), np.full(R, Lp)])
        T = max(Ls, Lp) - 1  # the samples a solve unwinds
        self._sig = np.zeros((K + R, 2 * T))  # the newest samples of every signal
        self._block = self._sig  # the last block's samples, with their history
        self._last: concurrent.futures.Future | None = None  # the latest task queued
        self.reset()

    @property
    def hu(self) -> np.ndarray:
        """The drives' history the next block's rows start from, (K, Ls - 1)."""
        return self._sig[:self.K, self._sig.shape[1] - (self.Ls - 1):]

    @property
    def hx(self) -> np.ndarray:
        """The references' history, (R, Lp - 1)."""
        return self._sig[self.K:, self._sig.shape[1] - (self.Lp - 1):]

    @property
    def forget(self) -> float:
        return self._forget

    @forget.setter
    def forget(self, value: float):
        value = float(value)
        if value != self._forget:  # the correlations hold one rate: fold them first
            if self.weight > 0 or self._base is not None:
                self._fold()
            self._forget = value

    def reset(self):
        """Forget every equation (the histories of u and x stay)."""
        self._C, self._ee = np.zeros((self.K, self.M)), np.zeros(self.K)
        self.weight = 0.0  # sum of the equations' weights
        self._restart(None)

    def _restart(self, base: concurrent.futures.Future | None):
        """Correlations from zero at this sample; ``base`` (a future of a matrix, or None):
        the equations before it."""
        self._Rn = np.zeros((len(self._lag0), self.M))  # R_c[(d, k)](n), row c
        self._sig0 = self._sig  # the samples before the start
        self._decay0 = 1.0  # forget ** (samples since the start)
        self._base, self._base_decay = base, 1.0

    def _snapshot(self) -> tuple:
        # every array in it is replaced, never written in place, by later blocks
        return (self._Rn, self._sig, self._sig0, self._decay0, self._base,
                self._base_decay, self._forget)

    def _fold(self, lost: np.ndarray | None = None):
        """The equations so far (less the weighted rows ``lost``) become the base."""
        snap = self._snapshot()

        def fold():
            G = self._gram(snap)
            if lost is not None:
                G -= lost.T @ lost
            return G
        self._restart(self._queue(fold))

    # -- on the solve thread, in order --------------------------------------------------
    def _queue(self, fn, *args) -> concurrent.futures.Future:
        self._last = _solver().submit(fn, *args)
        return self._last

    def _gram(self, snap: tuple) -> np.ndarray:
        """G = A'A (weighted, symmetric) from a snapshot."""
        from . import kernels

        Rn, sig, sig0, decay0, base, base_decay, lam = snap
        G = np.empty((self.M, self.M))
        kernels.lagged_gram(Rn, sig, sig0, lam, decay0, self._lens, self._lag0, G)
        if base is not None:
            G += base_decay * base.result()  # (queued before: done)
        return G

    @staticmethod
    def _regularized(G: np.ndarray) -> np.ndarray:
        """G with a tiny ridge relative to each regressor's own power: the drives and the
        reference may differ in level by any factor (a ridge relative to the mean power
        would shrink the weaker block: S 40 dB louder than P came out too small)."""
        G[np.diag_indices_from(G)] += 1e-9 * np.diag(G) + 1e-300
        return G

    # -- the caller's side --------------------------------------------------------------
    @property
    def G(self) -> np.ndarray:
        """A'A (weighted), symmetric."""
        snap = self._snapshot()
        return self._queue(lambda: self._gram(snap)).result()

    @property
    def C(self) -> np.ndarray:
        """A'e (weighted), (M, K)."""
        return self._C.T

    @property
    def ee(self) -> np.ndarray:
        return self._ee

    def rows(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Regressor rows of the block (x, u), without consuming it: (B, M)."""
        return np.hstack([lagged(self.hu, u, self.Ls), lagged(self.hx, x, self.Lp)])

    def update(self, x: np.ndarray, u: np.ndarray, e: np.ndarray | None):
        """Consume a block: x (R, B), u (K, B), e (K, B) or None (lost: the histories
        advance and its time counts, no equation is added)."""
        from . import kernels

        B = x.shape[1]
        lost = self.rows(x, u) if e is None else None
        sig = np.concatenate([self._sig, np.concatenate([u, x], axis=0)], axis=1)
        lam = self._forget
        decay = lam ** B
        w = lam ** np.arange(B - 1, -1, -1.0)  # each row's weight at the block's end
        self._Rn = decay * self._Rn
        C, ee = decay * self._C, decay * self._ee
        E = np.zeros((0, B)) if e is None else np.ascontiguousarray(e, dtype=np.float64)
        kernels.lagged_correlate(sig, B, self._lens, self._lag0, w, E, self._Rn, C, ee)
        self._C, self._ee = C, ee
        self._block = sig  # for :meth:`prediction`
        self._sig = np.ascontiguousarray(sig[:, sig.shape[1] - self._sig.shape[1]:])
        self._decay0 *= decay
        self._base_decay *= decay
        self.weight *= decay
        if e is None:
            self._fold(lost=lost * np.sqrt(w)[:, None])
        else:
            self.weight += float(np.sum(w))

    def prediction(self, theta: np.ndarray) -> np.ndarray:
        """The last block's regressor rows times ``theta`` (Q, M): (Q, B)."""
        from . import kernels

        sig = self._block
        B = sig.shape[1] - self._sig.shape[1]
        out = np.empty((theta.shape[0], B))
        kernels.lagged_apply(sig, B, self._lens, self._lag0, theta, out)
        return out

    def solve(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(S_hat (K, K, Ls), P_hat (K, R, Lp), residual power per mic of the fit)."""
        sol = self.solve_later(with_var=False).result()
        return sol.S, sol.P, sol.res

    def solve_later(self, with_var: bool = True) -> concurrent.futures.Future:
        """The :class:`Solution` of the equations so far (with the S_hat taps' variance),
        solved on the solve thread (gathering G, the solve and the inverse take
        milliseconds, more than a frame's budget on a busy machine); the estimate goes on
        meanwhile."""
        snap, C, ee, weight = self._snapshot(), self._C, self._ee, self.weight
        return self._queue(lambda: _solve_normal(
            self._regularized(self._gram(snap)), C.T, ee, weight, self.K, self.Ls, self.Lp,
            with_var))

    def secondary_variance(self) -> np.ndarray | None:
        """diag((A'A)^-1) of the S_hat taps, (K, Ls) per speaker l and tap (one inverse:
        the residual power times it is each tap's variance); None if singular."""
        snap = self._snapshot()
        return self._queue(lambda: _secondary_variance(
            self._regularized(self._gram(snap)), self.K, self.Ls)).result()

    def fit_db(self, S: np.ndarray, res: np.ndarray, taps: int | None = None,
               var: np.ndarray | None = None) -> np.ndarray:
        """The misalignment each path of ``S`` (its first ``taps``) should have, from the
        estimate's own covariance (residual power x (A'A)^-1), without the truth: (K, K)
        dB. ``var``: :meth:`secondary_variance`, if at hand."""
        K, Ls = self.K, self.Ls
        n = Ls if taps is None else int(taps)
        var = self.secondary_variance() if var is None else var
        if var is None:
            return np.zeros((K, K))
        var = var[:, :n].sum(axis=1)
        num = res[:, None] * var[None, :]
        return 10 * np.log10(np.maximum(num, 1e-30) /
                             np.maximum(np.sum(S ** 2, axis=-1), 1e-30))

    def support(self, S: np.ndarray, res: np.ndarray, z: float = 4.0,
                guard: int = 4, var: np.ndarray | None = None) -> int:
        """Taps of ``S`` worth keeping: up to the last one that stands ``z`` standard
        deviations (from the estimate's covariance) above zero on any path, plus
        ``guard``. What lies beyond is estimation noise: dropping it lowers the model's
        misalignment and what is built on it costs less (DecNet trains on it)."""
        Ls = self.Ls
        d = self.secondary_variance() if var is None else var  # (l, t)
        if d is None:
            return Ls
        sd = np.sqrt(np.maximum(res[:, None, None] * d[None, :, :], 0.0))  # (k, l, t)
        sig = np.nonzero(np.any(np.abs(S) > z * sd, axis=(0, 1)))[0]
        if not len(sig):
            return Ls
        return int(min(Ls, sig[-1] + 1 + guard))

    @staticmethod
    def predict(A: np.ndarray, S: np.ndarray, P: np.ndarray) -> np.ndarray:
        """The model's error for the regressor rows A: (K, B)."""
        K = S.shape[0]
        theta = np.concatenate([S.reshape(K, -1), P.reshape(K, -1)], axis=1)  # (K, M)
        return (A @ theta.T).T


class Solution(NamedTuple):
    """One solve of the normal equations: S_hat (K, K, Ls), P_hat (K, R, Lp), the
    residual power per mic, and diag((A'A)^-1) of the S_hat taps (K, Ls) or None."""
    S: np.ndarray
    P: np.ndarray
    res: np.ndarray
    var: np.ndarray | None


def _solve_normal(G: np.ndarray, C: np.ndarray, ee: np.ndarray, weight: float, K: int,
                  Ls: int, Lp: int, with_var: bool) -> Solution:
    """``G``: its upper triangle is read."""
    import scipy.linalg

    U = _cholesky(G)  # G is symmetric positive definite: Cholesky, one factor for both
    if U is not None:
        theta = scipy.linalg.cho_solve((U, False), C, check_finite=False)
    else:
        full = np.triu(G) + np.triu(G, 1).T
        theta = np.linalg.lstsq(full, C, rcond=None)[0]  # (M, K)
    S = theta[:K * Ls].T.reshape(K, K, Ls)
    P = theta[K * Ls:].T.reshape(K, -1, Lp)
    # residual energy of the weighted equations: e'e - 2 theta'C + theta'G theta
    res = ee - np.einsum('mk,mk->k', theta, C)
    res = np.maximum(res, 0.0) / max(weight, 1.0)
    return Solution(S, P, res, _secondary_variance(G, K, Ls, U) if with_var else None)


def _cholesky(G: np.ndarray) -> np.ndarray | None:
    """The upper Cholesky factor U (G = U'U) from G's upper triangle; None if G is not
    positive definite."""
    from scipy.linalg.lapack import dpotrf

    U, info = dpotrf(G, lower=0, clean=1, overwrite_a=0)
    return U if info == 0 else None


def _secondary_variance(G: np.ndarray, K: int, Ls: int,
                        U: np.ndarray | None = None) -> np.ndarray | None:
    """diag(G^-1) of the first K Ls unknowns, from the Cholesky factor (G^-1 = U^-1 U^-T:
    the squared row norms of U^-1), a third of a general inverse's work."""
    from scipy.linalg.lapack import dtrtri

    U = _cholesky(G) if U is None else U
    if U is None:
        return None
    Ui, info = dtrtri(U, lower=0)
    if info != 0:
        return None
    d = np.einsum('ij,ij->i', Ui[:K * Ls], Ui[:K * Ls])
    return d.reshape(K, Ls)


_SOLVER: tuple[int, concurrent.futures.ThreadPoolExecutor] | None = None


def one_blas_thread(scipy_too: bool = True):
    """Limit the BLAS libraries loaded to one thread (numpy's and scipy's wheels each load
    an OpenBLAS of their own; a limit reaches only those already loaded): ``scipy_too``
    loads scipy's first."""
    if scipy_too:
        import scipy.linalg  # noqa: F401  (its OpenBLAS)
    from threadpoolctl import threadpool_limits

    threadpool_limits(1, user_api='blas')


def _solver() -> concurrent.futures.ThreadPoolExecutor:
    """The process's solve thread (one; a forked child makes its own).

    Its first use limits the process's BLAS to one thread: the frame path and this thread
    are the process's work, and OpenBLAS's own workers spin-wait after every call they
    share and take the core the frame path runs on (measured in a 30-s identify session
    on two cores: c_fxlms's adaptation kernel 141 us a frame beside two BLAS threads,
    20 us beside one)."""
    global _SOLVER
    if _SOLVER is None or _SOLVER[0] != os.getpid():
        one_blas_thread()
        _SOLVER = (os.getpid(), concurrent.futures.ThreadPoolExecutor(
            1, thread_name_prefix='anc-identify-solve'))
    return _SOLVER[1]
