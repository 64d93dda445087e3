"""The acoustic plant: streaming FIR paths with explicit state, and the session's signals.

``Plant.disturbance(x)`` gives d = P * x and ``Plant.error(u, d, eta)`` gives
e = d + S * u + eta, frame by frame; any framing gives the same numbers bit for bit as
one whole-signal call (a test says so). :func:`make_signals` draws the reference, the
disturbance and the background noise of a session from one seed.
"""

from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np

from . import kernels, noise
from .paths import PathSet


class FrameError(ValueError):
    """A frame with the wrong shape or non-finite samples."""


def check_frame(a, rows: int, what: str, n: int | None = None) -> np.ndarray:
    """Validate a (rows, N) frame: numeric, finite, right channel count (and length)."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] != rows or arr.shape[1] < 1:
        raise FrameError(f'{what} frame must have shape ({rows}, N>=1), got {arr.shape}')
    if n is not None and arr.shape[1] != n:
        raise FrameError(f'{what} frame must have {n} samples, got {arr.shape[1]}')
    if not np.all(np.isfinite(arr)):
        raise FrameError(f'{what} frame contains NaN or Inf')
    return arr


_LINEAR = (0, np.ones(4))


class StreamingFIR:
    """MIMO FIR y[o] = sum_i h[o, i] * x[i] with explicit input history.

    ``speaker``: the loudspeakers' curve in front of it, as the fused loops take it
    (``Loudspeaker.kernel_args``); a plain FIR has none (kind 0); see :class:`SpeakerPaths`."""

    speaker = _LINEAR

    def __init__(self, h: np.ndarray):
        self.h = h
        self.reset()

    @property
    def h(self) -> np.ndarray:
        """The taps (O, I, Lh)."""
        return self._h

    @h.setter
    def h(self, h: np.ndarray):
        self._h = np.ascontiguousarray(h, dtype=np.float64)
        self.hr = np.ascontiguousarray(self._h[:, :, ::-1])  # reversed in time: the kernels'

    def reset(self, frame: int = 1024):
        O, I, Lh = self.h.shape
        self.buf = np.zeros((I, kernels.buffer_size(Lh, frame)))
        self.pos = np.array([Lh, Lh, Lh], dtype=np.int64)

    def _capacity(self, n: int):
        if n > self.buf.shape[1] - self.h.shape[2]:
            keep = self.h.shape[2]
            old = self.buf[:, self.pos[0] - keep:self.pos[0]].copy()
            self.reset(n)
            self.buf[:, :keep] = old

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=np.float64)
        self._capacity(x.shape[1])
        y = np.empty((self.h.shape[0], x.shape[1]))
        kernels.fir_stream(self.hr, self.buf, self.pos, x, y, 0, x.shape[1])
        return y

    def state(self) -> dict[str, np.ndarray]:
        keep = self.h.shape[2]
        return {'history': self.buf[:, self.pos[0] - keep:self.pos[0]].copy()}

    def load_state(self, st: dict[str, np.ndarray]):
        self.reset()
        self.buf[:, :self.h.shape[2]] = st['history']


class SpeakerPaths(StreamingFIR):
    """The secondary paths with the loudspeakers' curve in front: y = S * (c f(u / c)).
    A linear loudspeaker (or None) gives the plain FIR's numbers bit for bit."""

    def __init__(self, h: np.ndarray, loudspeaker=None):
        super().__init__(h)
        from .loudspeaker import LINEAR

        self.loudspeaker = loudspeaker or LINEAR
        self.speaker = self.loudspeaker.kernel_args()

    def __call__(self, u: np.ndarray) -> np.ndarray:
        if self.speaker[0] == 0:
            return super().__call__(u)
        u = np.ascontiguousarray(u, dtype=np.float64)
        v = np.empty_like(u)
        kernels.speaker_frame(self.speaker[0], self.speaker[1], u, v, 0, u.shape[1])
        return super().__call__(v)


class Plant:
    """Primary paths P (K, R, Lp) and secondary paths S (K, K, Ls) as streaming filters.

    ``secondary_taps``: hold S zero-padded to this length, so that
    :meth:`change_secondary` can later switch to secondary paths up to that long (a
    device's latency makes them longer); the loudspeakers' past drives stay in the
    paths' history across a change. ``loudspeaker``: a resolved
    :class:`anc_core.loudspeaker.Loudspeaker` in front of every secondary path (None:
    linear): e = d + S * (c f(u / c)) + eta."""

    def __init__(self, paths: PathSet, secondary_taps: int = 0, loudspeaker=None):
        self.paths = paths
        self.K, self.R = paths.K, paths.R
        self.primary = StreamingFIR(paths.primary)
        self.taps = max(int(secondary_taps), paths.Ls)
        self.secondary = SpeakerPaths(_pad_taps(paths.secondary, self.taps), loudspeaker)
        self.loudspeaker = self.secondary.loudspeaker

    def change_secondary(self, S: np.ndarray):
        """From the next sample on, the secondary paths are ``S`` (K, K, <= taps)."""
        S = np.asarray(S, dtype=np.float64)
        if S.shape[:2] != (self.K, self.K) or S.shape[2] > self.taps:
            raise ValueError(f'secondary change: paths of shape {S.shape} do not fit the '
                             f'plant ({self.K}, {self.K}, <= {self.taps})')
        self.secondary.h = np.ascontiguousarray(_pad_taps(S, self.taps))

    def reset(self):
        self.primary.reset()
        self.secondary.reset()

    def disturbance(self, x: np.ndarray) -> np.ndarray:
        """d = P * x for the next frame of the reference, (R, N) -> (K, N)."""
        return self.primary(check_frame(x, self.R, 'reference'))

    def error(self, u: np.ndarray, d: np.ndarray, eta: np.ndarray | None = None) -> np.ndarray:
        """e = d + S * f(u) + eta for the next frame of the drives, (K, N) -> (K, N)."""
        u = check_frame(u, self.K, 'drive')
        y = self.secondary(u)
        if eta is None:
            eta = np.zeros_like(y)
        return (d + y) + eta

    def state(self) -> dict[str, np.ndarray]:
        return {'primary_history': self.primary.state()['history'],
                'secondary_history': self.secondary.state()['history']}


@dataclasses.dataclass(frozen=True)
class Signals:
    """The open-loop signals of a session: reference x (R, n), disturbance d and eta (K, n)."""

    x: np.ndarray
    d: np.ndarray
    eta: np.ndarray


def eta_scale(d: np.ndarray, eta_db: float) -> np.ndarray:
    """Per-mic standard deviation of background noise at ``eta_db`` below each d's power."""
    if np.isnan(eta_db):
        raise ValueError('eta_db must be a number (use -inf for no background noise)')
    if eta_db == -np.inf:
        return np.zeros(d.shape[0])
    return np.sqrt(10.0 ** (eta_db / 10.0) * np.mean(d ** 2, axis=1))


BLOCK_S = 120.0  # sessions are drawn in blocks of this many seconds (see make_signals)


def block_samples(fs: int) -> int:
    return int(round(BLOCK_S * fs))


def _check_switch(paths: PathSet, switch, n: int | None):
    other, n0 = switch
    if other.fs != paths.fs or other.primary.shape[:2] != paths.primary.shape[:2]:
        raise ValueError(f'path change to {other.name!r}: fs or channel counts differ')
    if not np.array_equal(other.secondary, paths.secondary):
        raise ValueError(f'path change to {other.name!r}: secondary paths differ (only '
                         f'the primary paths may change)')
    if n0 < 0 or (n is not None and n0 > n):
        raise ValueError(f'path change at sample {n0} outside the session (0..{n})')


def make_signals(paths: PathSet, noise_kind: str, n: int, seed: int,
                 eta_db: float = -40.0, switch: tuple[PathSet, int] | None = None) -> Signals:
    """Reference, disturbance and background noise of one session, all from ``seed``.

    ``switch = (other, n0)``: from sample n0 on, the primary paths are those of ``other``
    (same secondary paths and fs), the path change of Fig. 6; the new paths act on the
    whole reference history, as a moved source would. eta keeps the level set by the
    first paths.

    A session longer than ``BLOCK_S`` seconds is drawn as :class:`SignalStream` draws it
    (blocks of ``BLOCK_S``, each at unit variance), so the simulator, which streams, and
    an offline run of any length see the same samples.
    """
    if switch is not None:
        _check_switch(paths, switch, n)
    if n > block_samples(paths.fs):
        x, d, eta = SignalStream(paths, noise_kind, seed, eta_db, switch).frame(0, n)
        return Signals(x, d, eta)
    rng = np.random.default_rng(seed)
    x = noise.make(noise_kind, n, paths.fs, rng, R=paths.R)
    d = StreamingFIR(paths.primary)(x)
    eta = eta_scale(d, eta_db)[:, None] * rng.standard_normal(d.shape)
    if switch is not None:
        d2 = StreamingFIR(switch[0].primary)(x)
        d[:, switch[1]:] = d2[:, switch[1]:]
    return Signals(x, d, eta)


def _pad_taps(S: np.ndarray, L: int) -> np.ndarray:
    S = np.asarray(S, dtype=np.float64)
    if S.shape[2] >= L:
        return S
    return np.concatenate([S, np.zeros(S.shape[:2] + (L - S.shape[2],))], axis=2)


@dataclasses.dataclass(frozen=True)
class SecondaryChange:
    """The plant's secondary paths become ``S`` at sample ``n0`` (``text``: as given)."""

    S: np.ndarray
    n0: int
    text: str

    def frame(self, N: int) -> int:
        """The first frame of N samples played on the new paths (the first that starts at
        or after n0)."""
        return -(-self.n0 // N)


CHANGE_FORMS = "'SPEC@SECONDS' (a path set: built-in, NAME~SEED or .npz), " \
               "'delay:N@SECONDS' or 'gain:DB@SECONDS'"


def parse_secondary_change(text: str, ps: PathSet) -> SecondaryChange | None:
    """'' -> None; 'SPEC@T' (the secondary paths of path set SPEC), 'delay:N@T' (N more
    samples on every secondary path: a device's latency) or 'gain:DB@T' (every secondary
    path DB louder) -> the change, from T seconds on."""
    from . import pathsets
    from .paths import PathSetError

    text = (text or '').strip()
    if not text:
        return None
    what, sep, when = text.rpartition('@')
    if not sep or not what:
        raise ValueError(f'secondary change {text!r}: expected {CHANGE_FORMS}')
    try:
        t = float(when)
    except ValueError:
        raise ValueError(f'secondary change {text!r}: {when!r} is not a time in seconds') \
            from None
    if not (math.isfinite(t) and t >= 0):
        raise ValueError(f'secondary change {text!r}: the time must be >= 0 s')
    S = ps.secondary
    if what.startswith('delay:'):
        try:
            n = int(what[6:])
        except ValueError:
            n = -1
        if not 0 <= n <= 4096:
            raise ValueError(f'secondary change {text!r}: delay must be an integer number '
                             f'of samples in 0 .. 4096')
        S2 = np.concatenate([np.zeros(S.shape[:2] + (n,)), S], axis=2)
    elif what.startswith('gain:'):
        try:
            g = float(what[5:])
        except ValueError:
            g = math.nan
        if not (math.isfinite(g) and -60 <= g <= 60):
            raise ValueError(f'secondary change {text!r}: gain must be a number of dB in '
                             f'-60 .. 60')
        S2 = S * 10 ** (g / 20)
    else:
        try:
            other = pathsets.resolve(what, fs=ps.fs)
        except PathSetError as exc:
            raise ValueError(f'secondary change {text!r}: {exc}') from None
        if other.K != ps.K:
            raise ValueError(f'secondary change {text!r}: {other.name!r} has K = {other.K}, '
                             f'the plant K = {ps.K}')
        S2 = other.secondary
    return SecondaryChange(np.ascontiguousarray(S2), int(round(t * ps.fs)), text)


def parse_scenario(text: str, fs: int):
    """'' -> None; 'switch:NAME@SECONDS' -> (PathSet NAME, sample index)."""
    from . import pathsets

    text = (text or '').strip()
    if not text:
        return None
    if not text.startswith('switch:') or '@' not in text:
        raise ValueError(f"scenario {text!r}: expected '' or 'switch:PATHS@SECONDS' "
                         f"(e.g. 'switch:room-moved@35')")
    name, _, when = text[len('switch:'):].rpartition('@')
    try:
        t = float(when)
    except ValueError:
        raise ValueError(f'scenario {text!r}: {when!r} is not a time in seconds') from None
    if not t >= 0:
        raise ValueError(f'scenario {text!r}: the switch time must be >= 0 s')
    return pathsets.resolve(name, fs=fs), int(round(t * fs))


class SignalStream:
    """Session signals, block by block (the simulator; :func:`make_signals` beyond
    ``BLOCK_S``).

    One generator drawn in blocks of ``block`` samples (default ``BLOCK_S`` seconds), each
    block normalized to unit variance on its own (the car and tonal generators restart their
    drifts at block edges; one block of the session's length gives :func:`make_signals`'s
    samples), the primary paths as streaming filters, eta at the level set by the first
    paths on the first block. A path
    change ``switch = (other, n0)`` runs both primary filters all along and switches the
    output at n0, like :func:`make_signals`.

    ``prefetch``: draw the next block in a worker thread once half of the current one has
    been served, so that a wall-clock caller never waits for a block (30-50 ms on `room`,
    2-3 frame periods) at a block edge. The samples are the same either way; ``total``
    (samples; None = endless) stops it drawing past the session's end.
    """

    def __init__(self, paths: PathSet, noise_kind: str, seed: int, eta_db: float = -40.0,
                 switch: tuple[PathSet, int] | None = None, block: int | None = None,
                 prefetch: bool = False, total: int | None = None):
        if switch is not None:
            _check_switch(paths, switch, None)
        self.paths, self.kind = paths, noise_kind
        self.block = int(block or block_samples(paths.fs))
        self.rng = np.random.default_rng(seed)
        self.fir = StreamingFIR(paths.primary)
        self.switch = switch
        self.fir2 = StreamingFIR(switch[0].primary) if switch else None
        self.eta_db = eta_db
        self.scale = None
        self.n = 0  # samples produced so far
        self.x = self.d = self.eta = np.zeros((0, 0))
        self.base = 0  # sample index of the current block's first sample
        self.total = total
        self.pool = None
        if prefetch:
            import concurrent.futures

            self.pool = concurrent.futures.ThreadPoolExecutor(
                1, thread_name_prefix='signal-block')
        self.ahead = None  # the next block's Future, while prefetching
        # the thread that drew each of the last blocks
        self.drawn_by: collections.deque[str] = collections.deque(maxlen=16)

    def _draw(self, start: int):
        """The block that starts at sample ``start`` (blocks are drawn in order)."""
        import threading

        self.drawn_by.append(threading.current_thread().name)
        x = noise.make(self.kind, self.block, self.paths.fs, self.rng, R=self.paths.R)
        d = self.fir(x)
        if self.scale is None:  # the level set by the first paths, as in make_signals
            self.scale = eta_scale(d, self.eta_db)
        if self.fir2 is not None:
            d2 = self.fir2(x)
            n0 = self.switch[1] - start
            if n0 < self.block:
                d[:, max(n0, 0):] = d2[:, max(n0, 0):]
        eta = self.scale[:, None] * self.rng.standard_normal(d.shape)
        return x, d, eta

    def _next_block(self):
        if self.ahead is not None:
            blk, self.ahead = self.ahead.result(), None
        else:
            blk = self._draw(self.n)
        self.base = self.n
        self.x, self.d, self.eta = blk
        self.n += self.block

    def frame(self, start: int, N: int):
        """(x, d, eta) of samples start .. start + N (frames are asked for in order)."""
        parts = []
        while start + N > self.n:
            if start < self.n:
                parts.append(self._slice(start, self.n))
                N -= self.n - start
                start = self.n
            self._next_block()
        parts.append(self._slice(start, start + N))
        if (self.pool is not None and self.ahead is None
                and start + N >= self.base + self.block // 2
                and (self.total is None or self.n < self.total)):
            self.ahead = self.pool.submit(self._draw, self.n)
        return tuple(np.concatenate([p[i] for p in parts], axis=1) for i in range(3))

    def close(self):
        """Stop prefetching (a block being drawn is finished and dropped)."""
        if self.pool is not None:
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.pool, self.ahead = None, None

    def _slice(self, a, b):
        i, j = a - self.base, b - self.base
        return self.x[:, i:j], self.d[:, i:j], self.eta[:, i:j]
