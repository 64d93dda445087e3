"""The bound of a decoupled structure: what K filters of L taps feeding a decoupler can reach.

A decoupled controller (``decnet_lms``, ``inverse_fxlms``) drives u = H(y_w) with
y_w = W x, so the plant its filters W see is the decoupled plant G = S * H, not S. The
*structure bound* is the Wiener solution of that plant: the optimal causal filters of L
taps from the reference to y_w, on the session's reference statistics, as
:func:`anc_core.wiener.wiener_solution` computes it for S. Any update of this
structure (Eq. (18), or one filtered through G) ends at or above it; the Wiener bound of S
is the bound of every linear controller of L taps. Where the decoupler leaves a residual
(a causal inverse of S to a pure delay cannot be exact), the structure bound sits above the
Wiener one, and no LMS can close that gap.

H is the decoupler's linear response: exact for a FIR decoupler, the least-squares FIR of
its response to white inputs at its nominal level for DecNet (which stays within 0.1 dB of
its linear start on linear paths, docs/models.md). :func:`decoupled_fir` is G = S * H as an
FIR (K, K, Ls + D - 1): the secondary model an update through G adapts on.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .paths import PathSet


def decoupler_fir(decoupler, K: int, D: int | None = None, n: int = 8192,
                  seed: int = 4321) -> np.ndarray:
    """H (K, K, D): H[l, j, m] the response of speaker drive l to input j, m samples back.

    A decoupler with an FIR ``h`` (K, K, D) is exact; otherwise (DecNet) the least-squares
    FIR of its streamed output for independent white inputs at its nominal level
    (``scale``), over D taps (its window, ``D``, by default)."""
    h = getattr(decoupler, 'h', None)
    if h is not None:
        return np.asarray(h, dtype=np.float64)
    D = int(D or getattr(decoupler, 'D', 32))
    level = float(getattr(decoupler, 'scale', 1.0))
    rng = np.random.default_rng(seed)
    y = level * rng.standard_normal((K, n + D))
    decoupler.reset()
    u = np.concatenate([decoupler(y[:, a:a + 1024]) for a in range(0, y.shape[1], 1024)],
                       axis=1)
    decoupler.reset()
    # regressors: y_j(t - m) for every j and m < D, t from D on (past the warm-up)
    t = np.arange(D, n + D)
    X = np.stack([y[j, t - m] for j in range(K) for m in range(D)], axis=1)  # (n, K D)
    coef, *_ = np.linalg.lstsq(X, u[:, t].T, rcond=None)  # (K D, K)
    return coef.T.reshape(K, K, D)


DUST = 1e-9  # taps of G below this fraction of its largest are rounding: set to zero


def decoupled_fir(S: np.ndarray, H: np.ndarray) -> np.ndarray:
    """G = S * H (K, K, Ls + D - 1): G[k, j] = sum_l s_kl * h_lj. Taps below DUST of the
    largest are the rounding of a designed inverse, and are zeroed: a normalized update
    through G would otherwise divide by the power of a filtered reference of 1e-17 before
    the true onset (steps of 1e30, a divergence the delay form does not have)."""
    K, _, Ls = S.shape
    D = H.shape[2]
    G = np.zeros((K, K, Ls + D - 1))
    for k in range(K):
        for j in range(K):
            for l in range(K):
                G[k, j] += np.convolve(S[k, l], H[l, j])
    G[np.abs(G) < DUST * np.max(np.abs(G))] = 0.0
    return G


@dataclasses.dataclass(frozen=True)
class Bound:
    """The steady state of one structure: per-mic error power and NR (dB, ``d_power`` over
    ``e_power``), and the total."""

    nr_db: np.ndarray
    nr_db_total: float
    e_power: np.ndarray
    d_power: np.ndarray


def _bound(ps: PathSet, secondary: np.ndarray, rxx: np.ndarray, L: int) -> Bound:
    from .wiener import wiener_solution

    model = dataclasses.replace(ps, secondary=np.ascontiguousarray(secondary))
    sol = wiener_solution(model, rxx, L)
    e = np.maximum(sol.e_power, 1e-30 * np.max(sol.d_power))
    return Bound(nr_db=10 * np.log10(sol.d_power / e),
                 nr_db_total=float(10 * np.log10(np.sum(sol.d_power) / np.sum(e))),
                 e_power=e, d_power=sol.d_power)


def wiener_bound(ps: PathSet, rxx: np.ndarray, L: int) -> Bound:
    """The Wiener bound of the paths themselves (filters driving S)."""
    return _bound(ps, ps.secondary, rxx, L)


def structure_bound(ps: PathSet, G: np.ndarray, rxx: np.ndarray, L: int) -> Bound:
    """The bound of K filters of L taps feeding a decoupler whose decoupled plant is the
    FIR ``G`` (K, K, Lg) (:func:`decoupled_fir`)."""
    if G.shape[:2] != (ps.K, ps.K):
        raise ValueError(f'decoupled plant must be (K, K, Lg) with K = {ps.K}, got '
                         f'{G.shape}')
    return _bound(ps, G, rxx, L)


def bounds(ps: PathSet, decoupler, x: np.ndarray, L: int = 160) -> dict:
    """The Wiener bound and the decoupler's structure bound on the reference ``x`` (R, n):
    per-mic NR (dB) and totals, as JSON-ready numbers."""
    from .metrics import autocorr

    rxx = autocorr(np.asarray(x, dtype=np.float64), L + ps.Lp + ps.Ls)
    H = decoupler_fir(decoupler, ps.K)
    w, s = wiener_bound(ps, rxx, L), structure_bound(ps, decoupled_fir(ps.secondary, H),
                                                     rxx, L)
    return {'wiener_db': np.round(w.nr_db, 2).tolist(), 'wiener_db_total':
            round(w.nr_db_total, 2), 'structure_db': np.round(s.nr_db, 2).tolist(),
            'structure_db_total': round(s.nr_db_total, 2), 'L': int(L),
            'decoupler_taps': int(H.shape[2])}


CROSSTALK_TAUS = (0, 1, 2, 3)  # the delays a crosstalk-only decoupler is tried at
TIE_DB = 0.5  # bounds this close count as equal: the smaller delay is taken
_CHOICES: dict = {}


def choose_target(ps: PathSet, L: int = 160, D: int = 32,
                  delay_tau: int | None = None) -> dict:
    """The decoupler target and delay whose structure bound is highest on ``ps`` (its
    secondary paths being the controller's model), measured with the least-squares linear
    decoupler of D taps (what DecNet starts from and stays near) on a white reference:
    the paper's delay target at ``delay_tau`` (default: the primary delay minus one) and
    the crosstalk-only target at CROSSTALK_TAUS (below the primary delay); of bounds within
    TIE_DB of the best, the one of least delay. Returns
    {'target', 'tau', 'structure_db', 'candidates': [(target, tau, dB), ...],
    'wiener_db'}; memoized per set, L and D."""
    from .inverse import ls_inverse

    pd = int(ps.direct_delays()['primary'].min())
    dtau = max(pd - 1, 0) if delay_tau is None else int(delay_tau)
    key = (ps.digest(), int(L), int(D), dtau)
    if key in _CHOICES:
        return _CHOICES[key]
    rxx = np.zeros((ps.R, ps.R, L + ps.Lp + ps.Ls + D))
    rxx[np.arange(ps.R), np.arange(ps.R), 0] = 1.0  # white, unit power
    cands = []
    for target, tau in [('delay', dtau)] + [('crosstalk', t) for t in CROSSTALK_TAUS
                                           if t < pd]:
        try:
            H = ls_inverse(ps.secondary, D, tau, target)
        except ValueError:
            continue
        b = structure_bound(ps, decoupled_fir(ps.secondary, H), rxx, L)
        cands.append((target, tau, round(b.nr_db_total, 2)))
    # the best bound, or the least delay within TIE_DB of it (less delay in the loop: on a
    # jittered `room` seat the update through G of tau 1 diverged where tau 0, 0.05 dB
    # lower, did not)
    top = max(c[2] for c in cands)
    best = min((c for c in cands if c[2] >= top - TIE_DB), key=lambda c: (c[1], -c[2]))
    out = {'target': best[0], 'tau': best[1], 'structure_db': best[2], 'candidates': cands,
           'wiener_db': round(wiener_bound(ps, rxx, L).nr_db_total, 2)}
    _CHOICES[key] = out
    return out


SHAPED_TAUS = (0, 1, 2, 3, 4, 6, 8)  # the delays an all-pass or equalizing decoupler is tried at
_SHAPED_TAU: dict = {}


def target_tau(ps: PathSet, target: str, L: int = 160, D: int = 32) -> dict:
    """The delay of a decoupler that keeps or shapes the direct paths (``decnet_target``
    'crosstalk', 'allpass' or 'equalize': a crosstalk residual or a non-minimum-phase part
    may ask a delay to be reached causally) whose structure bound is highest on ``ps``
    (white reference, the least-squares decoupler of D taps), of bounds within TIE_DB of
    the best the least; below the primary delay. Returns
    {'tau', 'structure_db', 'candidates': [(tau, dB), ...]}; memoized per set, target, L
    and D."""
    from .inverse import ls_inverse

    if target not in ('crosstalk', 'allpass', 'equalize'):
        raise ValueError(f'target_tau: target must be crosstalk, allpass or equalize, got '
                         f'{target!r}')
    pd = int(ps.direct_delays()['primary'].min())
    key = (ps.digest(), target, int(L), int(D))
    if key in _SHAPED_TAU:
        return _SHAPED_TAU[key]
    stored = _stored_choice(key)  # 1-2.5 s of least squares: kept on disk, per set
    if stored is not None:
        _SHAPED_TAU[key] = stored
        return stored
    rxx = np.zeros((ps.R, ps.R, L + ps.Lp + ps.Ls + D))
    rxx[np.arange(ps.R), np.arange(ps.R), 0] = 1.0
    cands = []
    for tau in (t for t in SHAPED_TAUS if t < pd):
        H = ls_inverse(ps.secondary, D, tau, target)
        b = structure_bound(ps, decoupled_fir(ps.secondary, H), rxx, L)
        cands.append((tau, round(b.nr_db_total, 2)))
    if not cands:
        raise ValueError(f'{ps.name!r}: no delay below the primary delay ({pd} samples)')
    top = max(c[1] for c in cands)
    tau, db = min((c for c in cands if c[1] >= top - TIE_DB), key=lambda c: c[0])
    out = {'tau': tau, 'structure_db': db, 'candidates': cands}
    _SHAPED_TAU[key] = out
    _store_choice(key, out)
    return out


CHOICE_VERSION = 1  # of the rule above (SHAPED_TAUS, TIE_DB, the targets' definitions)


def _choice_file(key):
    import hashlib

    from .cache import cache_dir
    blob = repr((CHOICE_VERSION, TIE_DB, SHAPED_TAUS) + tuple(key))
    return cache_dir() / 'structure' / f'{hashlib.sha256(blob.encode()).hexdigest()[:16]}.json'


def _stored_choice(key) -> dict | None:
    """A choice kept by :func:`_store_choice`; None if absent or unreadable."""
    import json

    try:
        d = json.loads(_choice_file(key).read_text())
        return {'tau': int(d['tau']), 'structure_db': float(d['structure_db']),
                'candidates': [(int(t), float(v)) for t, v in d['candidates']]}
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _store_choice(key, out: dict):
    import json
    import os

    f = _choice_file(key)
    try:
        f.parent.mkdir(parents=True, exist_ok=True)
        tmp = f.with_suffix(f'.{os.getpid()}.tmp')
        tmp.write_text(json.dumps(out))
        os.replace(tmp, f)
    except OSError:
        pass  # a read-only cache: computed again next time


def delay_update_fixed_point(ps: PathSet, G: np.ndarray, tau: int, L: int = 160,
                             x: np.ndarray | None = None, n: int = 2000 * 20,
                             seed: int = 11) -> dict:
    """Where the paper's update (Eq. (18): w_k += mu e_k x(n - tau), no prefiltering, no
    leakage, full band) comes to rest when the decoupled plant is ``G`` rather than exactly
    z^-tau I, and what it leaves.

    Its fixed point makes every e_k uncorrelated with x(n - tau - m), m < L:
    sum_j sum_i G_kj[tau + m - i] w_j[i] = -p_k[tau + m] for a white unit reference (one
    reference; K L equations, K L unknowns; p_k the primary path to mic k). The steady
    error is then d + G * w * x on ``x`` (default: white, ``n`` samples of ``seed``).
    Returns {'W' (K, 1, L), 'nr_db' per mic, 'nr_db_total', 'stable'}: ``stable`` whether
    the mean update (-G-correlation matrix) has every eigenvalue in the right half-plane,
    i.e. whether a small step converges there at all."""
    if ps.R != 1:
        raise ValueError(f'delay_update_fixed_point takes one reference, the set has '
                         f'R = {ps.R}')
    K = ps.K
    G = np.asarray(G, dtype=np.float64)
    Lg = G.shape[2]
    A = np.zeros((K * L, K * L))
    b = np.zeros(K * L)
    p = ps.primary[:, 0, :]
    for k in range(K):
        for m in range(L):
            row = k * L + m
            lag = tau + m
            if lag < p.shape[1]:
                b[row] = -p[k, lag]
            for j in range(K):
                i = np.arange(L)
                g = lag - i
                ok = (g >= 0) & (g < Lg)
                A[row, j * L + i[ok]] = G[k, j, g[ok]]
    w = np.linalg.solve(A, b).reshape(K, 1, L)
    stable = bool(np.all(np.linalg.eigvals(A).real > 0))
    if x is None:
        x = np.random.default_rng(seed).standard_normal((1, n))
    from .plant import StreamingFIR
    d = StreamingFIR(ps.primary)(x)
    y = StreamingFIR(w)(x)
    e = d + StreamingFIR(G)(y)
    skip = ps.Lp + Lg + L
    dp, ep = np.mean(d[:, skip:] ** 2, axis=1), np.mean(e[:, skip:] ** 2, axis=1)
    return {'W': w, 'nr_db': 10 * np.log10(dp / ep),
            'nr_db_total': float(10 * np.log10(np.sum(dp) / np.sum(ep))), 'stable': stable}
