"""The control loop on a sound card's stream, without JACK or ROS: rate conversion between
the device rate and the control rate, the audio node's process cycle over a
:class:`~anc_core.runtime.ControllerRuntime`, and the JACK plant that plays the plant
on the same stream.

A cycle of P device samples: capture (R reference + K error mics) -> down to the control
rate fs -> whole frames of N samples go through the runtime (reference b, its drive,
error b) -> the drives up to the device rate -> a playback queue that the next cycles
empty. Nothing in the cycle builds or trains: the runtime's measured models and the
parameters' swaps are built in another thread (:class:`AudioLoop` ``builder``), and the
controllers they make are handed over at a cycle boundary.

Latency is counted in control samples: a frame's drive plays after its N samples have
been captured, plus the converters' delay, plus the queue that keeps a cycle's playback
whole, plus the audio chain's periods. :func:`loop_budget` states the parts that the loop
itself adds; the identified secondary paths carry the whole of it (the controller
measures its paths through the chain).
"""

from __future__ import annotations

import collections
import dataclasses
import math
import queue
import threading
import time

import numpy as np
import scipy.signal

from . import metrics, plant
from .paths import PathSet
from .session import SessionConfig

QUALITIES = ('low_latency', 'LQ', 'MQ', 'HQ')  # low_latency: IIR band limit + soxr 'QQ'
# The time a frame's computation is given beside the cycle by default in a split loop,
# whose frames go out over DDS.
COMPUTE_S = 0.004
SILENCE = 1e-5  # the plant's loudspeakers are silent 100 dB below the loudest they played


class AudioError(ValueError):
    pass


# The low-latency converters' band limit: an elliptic low-pass at the device rate, flat to
# 0.1 dB up to BAND x the control rate and BAND_STOP_DB down from (1 - BAND) x it on, so
# that nothing folds into [0, BAND fs] less than BAND_STOP_DB below the tone that causes it.
BAND = 0.45
BAND_STOP_DB = 60.0


class Bridge:
    """Streaming conversion of C channels from ``rate_in`` to ``rate_out``: blocks (C, n)
    in, blocks (C, m) out, m as the rates give (state kept across blocks).

    ``quality`` 'low_latency' (default): the band limit (an elliptic IIR low-pass at the
    higher rate, scipy.signal, stateful; see BAND) and, when one rate is a whole multiple of
    the other, nothing else: every q-th filtered sample on the way down, each sample
    followed by q - 1 zeros (times q) before the filter on the way up. Other ratios go
    through soxr's quick cubic stream, which withholds no samples. 'LQ', 'MQ', 'HQ':
    soxr's linear-phase filters, clean but tens to hundreds of milliseconds late."""

    def __init__(self, rate_in: int, rate_out: int, channels: int,
                 quality: str = 'low_latency'):
        import soxr

        if quality not in QUALITIES:
            raise AudioError(f'resampler quality must be one of {", ".join(QUALITIES)}, '
                             f'got {quality!r}')
        if rate_in <= 0 or rate_out <= 0 or channels < 1:
            raise AudioError(f'rates {rate_in}, {rate_out} and channels {channels} must be '
                             f'positive')
        self.rate_in, self.rate_out, self.C = int(rate_in), int(rate_out), int(channels)
        hi, lo = max(self.rate_in, self.rate_out), min(self.rate_in, self.rate_out)
        self.q = hi // lo if quality == 'low_latency' and hi % lo == 0 else 0
        self.rs = None
        if not self.q:
            self.rs = soxr.ResampleStream(rate_in, rate_out, channels, dtype='float64',
                                          quality='QQ' if quality == 'low_latency'
                                          else quality)
        self.sos = self.zi = None
        if quality == 'low_latency' and rate_in != rate_out:
            n, wn = scipy.signal.ellipord(BAND * lo, (1 - BAND) * lo, 0.1, BAND_STOP_DB,
                                          fs=hi)
            self.sos = scipy.signal.ellip(n, 0.1, BAND_STOP_DB, wn, fs=hi, output='sos')
            self.zi = np.zeros((self.sos.shape[0], channels, 2))
        self.down = rate_out < rate_in
        self.phase = 0  # down, whole ratio: input samples until the next one kept

    def _band(self, x: np.ndarray) -> np.ndarray:
        if self.sos is None or not x.shape[1]:
            return x
        y, self.zi = scipy.signal.sosfilt(self.sos, x, axis=1, zi=self.zi)
        return y

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] != self.C:
            raise AudioError(f'a block of shape {x.shape}; expected ({self.C}, n)')
        if self.q and self.q > 1:
            if self.down:
                y = self._band(x)[:, self.phase::self.q]
                self.phase = (self.phase - x.shape[1]) % self.q
                return y
            up = np.zeros((self.C, x.shape[1] * self.q))
            up[:, ::self.q] = self.q * x
            return self._band(up)
        if self.q == 1:
            return x
        if self.down:
            x = self._band(x)
        y = self.rs.resample_chunk(np.ascontiguousarray(x.T)).T
        return y if self.down else self._band(y)


def measure_delay(fs: int, device_rate: int, quality: str = 'low_latency',
                  seconds: float = 2.0, block: int = 256, seed: int = 0) -> float:
    """The round trip of the converters, up to the device rate and back, in control
    samples, as a stream sees it: the samples they still withhold after the last block
    (soxr's linear-phase filters withhold their delay) plus the lag of the
    cross-correlation peak of white noise (band-limited to 0.4 fs) sent through both,
    interpolated between samples."""
    rng = np.random.default_rng(seed)
    n = int(seconds * fs)
    x = scipy.signal.sosfilt(scipy.signal.butter(8, 0.4 * fs, fs=fs, output='sos'),
                             rng.standard_normal(n))[None]
    up, down = Bridge(fs, device_rate, 1, quality), Bridge(device_rate, fs, 1, quality)
    step = max(1, block * fs // device_rate)
    y = np.concatenate([down(up(x[:, i:i + step])) for i in range(0, n, step)], axis=1)[0]
    m = min(len(y), n)
    return float(n - len(y) + _peak_lag(x[0, :m], y[:m]))


def _peak_lag(x: np.ndarray, y: np.ndarray) -> float:
    """The lag of y behind x (equal lengths) at the cross-correlation peak, in samples,
    interpolated between samples (a parabola through the peak)."""
    m = len(y)
    c = scipy.signal.correlate(y, x, mode='full', method='fft')[m - 1:]
    k = int(np.argmax(c[:m // 2]))
    frac = 0.0
    if 0 < k < m // 2 - 1:
        a, b, d = c[k - 1], c[k], c[k + 1]
        den = a - 2 * b + d
        frac = 0.5 * (a - d) / den if den else 0.0
    return k + frac


def aliasing_db(fs: int, device_rate: int, quality: str = 'low_latency',
                band: float = BAND, seconds: float = 1.0) -> dict:
    """What the converters let into the control band [0, ``band`` fs], in dB relative to
    the tone that causes it, the worst over tones on a grid: ``down``, a tone at the
    device rate from (1 - ``band``) fs up to the device's Nyquist frequency coming down
    (aliases and leakage in the band); ``up``, a tone in the band going up (its images
    above (1 - ``band``) fs at the device rate, which the plant's own low-pass may not
    remove)."""
    def power_db(y, lo, hi, rate):
        f, pxx = scipy.signal.periodogram(y, rate, window='hann')
        return 10 * np.log10(np.sum(pxx[(f >= lo) & (f <= hi)]) + 1e-30)

    out = {'down': -np.inf, 'up': -np.inf}
    n_dev, n_fs = int(seconds * device_rate), int(seconds * fs)
    for f in np.geomspace((1 - band) * fs, 0.49 * device_rate, 24):
        t = np.arange(n_dev) / device_rate
        y = Bridge(device_rate, fs, 1, quality)(np.sin(2 * np.pi * f * t)[None])[0]
        y = y[len(y) // 4:]  # past the filters' start
        ref = power_db(np.sin(2 * np.pi * 0.2 * fs * np.arange(len(y)) / fs), 0, fs / 2, fs)
        out['down'] = max(out['down'], power_db(y, 0, band * fs, fs) - ref)
    for f in np.linspace(0.05 * fs, band * fs, 12):
        t = np.arange(n_fs) / fs
        y = Bridge(fs, device_rate, 1, quality)(np.sin(2 * np.pi * f * t)[None])[0]
        y = y[len(y) // 4:]
        tone = power_db(y, 0, band * fs, device_rate)
        out['up'] = max(out['up'], power_db(y, (1 - band) * fs, device_rate / 2, device_rate)
                        - tone)
    return {k: round(float(v), 1) for k, v in out.items()}


def playback_prefill(P: int, frame_dev: float, margin: int) -> int:
    """The device samples of silence to queue before the first drive, so that a cycle's
    playback is whole from then on: frames of ``frame_dev`` device samples complete at
    cycle ends on the capture's grid, and the queue must never run dry over one pattern of
    cycles (``margin``: the converters' jitter, in device samples)."""
    need, have = 0, 0.0
    cycles = int(min(10_000, max(64, 4 * math.ceil(frame_dev / max(P, 1)) * 64)))
    done = 0
    for c in range(1, cycles + 1):
        frames = int((c * P) // frame_dev)  # frames whose samples were all captured
        have += (frames - done) * frame_dev
        done = frames
        if done:  # playing from the cycle that completed the first frame on
            have -= P
            need = max(need, -have)
    return int(math.ceil(need)) + int(margin)


def loop_budget(fs: int, device_rate: int, N: int, period: int, converters: float,
                prefill: int, device_periods: int = 0, compute_periods: int = 0,
                trip_periods: int = 0, quality: str = 'low_latency') -> dict:
    """What the loop adds between a sample at the capture ports and the drive computed from
    it at the playback ports, in control samples (the drive's sample j plays that much
    after the reference's sample j was captured). ``total`` is measured: band-limited noise
    through a loop of the same code and settings whose controller plays its reference back
    (:func:`measure_loop`), plus ``device_periods`` periods of a sound card's own capture
    and playback buffers (0 for a client such as the JACK plant, which JACK runs a
    period apart). Its parts: the frame (N); the converters' round trip; the
    ``compute_periods`` a frame's computation is given beside the cycle; the
    ``trip_periods`` a split loop's drives have to come back; and ``cycle``, the rest: the
    wait from a frame's completion to the cycle that can play its drive, with the queue
    that keeps every cycle's playback whole (about 0 when the period is much shorter than
    a frame, up to a period and the queue when it is longer). ``queue`` (``prefill``) is
    reported beside the parts, as part of ``cycle``."""
    r = device_rate / fs  # device samples per control sample
    measured = measure_loop(fs, device_rate, period, N, quality, compute_periods,
                            trip_periods)
    parts = {'frame': float(N), 'converters': round(float(converters), 2),
             'compute': round(compute_periods * period / r, 2),
             'round_trip': round(trip_periods * period / r, 2)}
    parts['cycle'] = round(measured - sum(parts.values()), 2)
    parts['device'] = round(device_periods * period / r, 2)
    parts['queue'] = round(prefill / r, 2)
    return {**parts, 'total': round(measured + parts['device'], 2)}


def compute_periods(device_rate: int, period: int, compute_s: float = -1.0) -> int:
    """The periods a frame's computation is given beside the cycle: enough for
    ``compute_s`` (-1: COMPUTE_S; 0: none, the frames are computed in the cycle)."""
    if compute_s < 0:
        compute_s = COMPUTE_S
    return int(math.ceil(compute_s * device_rate / period - 1e-9)) if compute_s > 0 else 0


def planned_budget(fs: int, device_rate: int, period: int, N: int,
                   quality: str = 'low_latency', compute_s: float = 0.0,
                   split: bool = False, round_trip_s: float = -1.0) -> dict:
    """The :func:`loop_budget` of an :class:`AudioLoop` (``split``: a
    :class:`SplitLoop`) before it is made (its converters measured, its queue computed),
    and ``converters`` to hand it."""
    conv = measure_delay(fs, device_rate, quality, block=period)
    prefill = playback_prefill(period, N * device_rate / fs,
                               margin=2 * math.ceil(device_rate / fs))
    if split and compute_s <= 0:
        compute_s = COMPUTE_S  # the frames go out over DDS from beside the cycle
    return loop_budget(fs, device_rate, N, period, conv, prefill,
                       compute_periods=compute_periods(device_rate, period, compute_s),
                       trip_periods=trip_periods(fs, device_rate, period, N, round_trip_s)
                       if split else 0,
                       quality=quality)


def trip_periods(fs: int, device_rate: int, period: int, N: int,
                 round_trip_s: float = -1.0) -> int:
    """The periods a :class:`SplitLoop` gives its drives to come back (-1: a frame)."""
    if round_trip_s < 0:
        round_trip_s = N / fs
    return max(compute_periods(device_rate, period, round_trip_s), 1)


def identify_taps(budget_total: float, fs: int) -> int:
    """The identified secondary paths' length for a loop of that latency: the latency and
    32 ms of acoustics after it."""
    return int(math.ceil(budget_total + 0.032 * fs))


@dataclasses.dataclass(frozen=True)
class AudioPlan:
    """An audio node's loop before it runs: ``ahead`` (the cycles from a block's capture to
    its answer), the latency ``budget`` (:func:`planned_budget`), the round trip a split
    loop gives its drives (``trip_s``, -1: a frame) and the ``session`` it announces."""

    ahead: int
    budget: dict
    trip_s: float
    session: SessionConfig

    @classmethod
    def of(cls, fs: int, K: int, R: int, N: int, device_rate: int, period: int,
           quality: str, compute_ms: float, round_trip_ms: float, split: bool,
           seconds: float, name: str, source: str) -> AudioPlan:
        """A block's answer plays ``ahead`` cycles after its capture (at least one; the
        time is its compute); the loop's latency, in samples at ``fs`` and rounded up, is
        the session's ``io_latency`` (the paths the controller identifies hold it)."""
        ahead = max(1, compute_periods(device_rate, period, compute_ms / 1e3))
        trip_s = round_trip_ms / 1e3 if round_trip_ms >= 0 else -1.0
        budget = planned_budget(fs, device_rate, period, N, quality,
                                ahead * period / device_rate, split, trip_s)
        session = SessionConfig(fs=fs, K=K, R=R, N=N, paths='', paths_name=f'jack:{name}',
                                paths_sha256='0' * 64, mode='realtime', noise='',
                                seconds=seconds, publish_disturbance=False, source=source,
                                io_latency=int(math.ceil(budget['total'])))
        return cls(ahead, budget, trip_s, session)


class _Stream:
    """What both loops share: the converters, the frames cut from the capture and the
    playback timeline.

    ``compute_s`` (-1: COMPUTE_S; 0: in the cycle): where the frames are computed. In the
    cycle, a frame's drive plays from the cycle that completed the frame on. Beside it
    (``compute_periods`` n >= 1), the cycle only queues its capture block (computed by
    :meth:`compute_pending`, in time for the next cycle) and plays the drives it finds:
    the drive of a frame that a cycle completed is due n cycles later, at a position on the
    playback timeline fixed when the first drive was due, so the loop's latency is n
    periods more and never drifts; a drive that comes later than its samples is played
    from where the timeline is (the cycle counted in ``late_drives``)."""

    def __init__(self, session, device_rate: int, period: int, quality: str,
                 source: str, compute_s: float):
        s = session
        self.fs, self.N, self.R, self.K = s.fs, s.N, s.R, s.K
        self.rate, self.P = int(device_rate), int(period)
        if self.P < 1 or self.rate < self.fs:
            raise AudioError(f'device rate {device_rate} Hz, period {period}: the rate must '
                             f'be at least the control rate ({self.fs} Hz), the period >= 1')
        self.quality = quality
        self.down = Bridge(self.rate, self.fs, self.R + self.K, quality)
        self.up = Bridge(self.fs, self.rate, self.K, quality)
        self.frame_dev = self.N * self.rate / self.fs
        self.prefill = playback_prefill(self.P, self.frame_dev,
                                        margin=2 * math.ceil(self.rate / self.fs))
        self.n_compute = compute_periods(self.rate, self.P, compute_s)
        self.inq = np.zeros((self.R + self.K, 0))  # control samples not yet in a frame
        self.b = 0  # the next frame
        self.src = source
        self.counts = collections.Counter(cycles=0, frames=0, late_drives=0, xruns=0)
        self.cycle_s = collections.deque(maxlen=1000)  # the cycle's own time
        self.frame_s = collections.deque(maxlen=1000)  # a capture block's computation
        self.round_trip_s: collections.deque = collections.deque(maxlen=1000)  # split
        # the playback timeline: chunks (first sample's position, samples) from the
        # drives; position 0 plays in cycle ``start`` (None: no drive due yet)
        self.chunks: collections.deque = collections.deque()
        self.queued = 0  # the timeline's length so far
        self.start: int | None = None
        self.captured: queue.SimpleQueue = queue.SimpleQueue()  # (cycle, block) to compute
        self.stop = threading.Event()

    def compute_pending(self):
        """The capture blocks queued and not yet computed, in this thread."""
        while True:
            try:
                c, cap = self.captured.get_nowait()
            except queue.Empty:
                return
            self.compute(c, cap)

    def compute(self, c: int, cap: np.ndarray):
        raise NotImplementedError

    # -- the cycle ------------------------------------------------------------------------
    def cycle(self, cap: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        cap = np.asarray(cap, dtype=np.float64)
        if cap.shape != (self.R + self.K, self.P):
            raise AudioError(f'a capture block of shape {cap.shape}; expected '
                             f'({self.R + self.K}, {self.P})')
        c = self.counts['cycles']
        if self.n_compute:
            self.captured.put((c, cap))
        else:
            self.compute(c, cap)
        out = self._playback(c)
        self.counts['cycles'] += 1
        self.cycle_s.append(time.perf_counter() - t0)
        return out

    def _playback(self, c: int) -> np.ndarray:
        """Cycle c's block of the timeline: what the drives put there (silence where
        none is)."""
        out = np.zeros((self.K, self.P))
        if self.start is None or c < self.start:
            return out
        a = (c - self.start) * self.P
        z = a + self.P
        have = a  # the timeline is whole up to here
        chunks = self.chunks
        while chunks:
            s0, chunk = chunks[0]
            s1 = s0 + chunk.shape[1]
            if s1 <= a:  # all of it is past
                chunks.popleft()
                continue
            if s0 >= z:
                break
            lo, hi = max(s0, a), min(s1, z)
            out[:, lo - a:hi - a] = chunk[:, lo - s0:hi - s0]
            if lo <= have:
                have = max(have, hi)
            if s1 <= z:
                chunks.popleft()
            else:
                break
        if have < z:
            self.counts['late_drives'] += 1
        return out

    # -- on the compute side ------------------------------------------------------------
    def _frames(self, cap: np.ndarray):
        """The whole frames (b, x, e) that the capture block completes."""
        self.inq = np.concatenate([self.inq, self.down(cap)], axis=1)
        N = self.N
        while self.inq.shape[1] >= N:
            f, self.inq = self.inq[:, :N], self.inq[:, N:]
            b = self.b
            self.b += 1
            self.counts['frames'] += 1
            yield b, f[:self.R], f[self.R:]

    def _play(self, c: int, u: np.ndarray):
        if self.start is None:  # the first drive: silence first, due n cycles on
            self.chunks.append((0, np.zeros((self.K, self.prefill))))
            self.queued = self.prefill
            self.start = c + self.n_compute
        y = self.up(u)
        self.chunks.append((self.queued, y))
        self.queued += y.shape[1]

    n_trip = 0  # cycles a drive has to come back (a split loop)

    def budget(self, converters: float | None = None, device_periods: int = 0) -> dict:
        if converters is None:
            converters = measure_delay(self.fs, self.rate, self.quality, block=self.P)
        return loop_budget(self.fs, self.rate, self.N, self.P, converters, self.prefill,
                           device_periods, self.n_compute, self.n_trip, self.quality)

    def report(self, ring: dict, budget: dict, ahead: int) -> dict:
        """The loop's counts and times for the node's report and diagnostics: ``ring``
        the C cycle's counts (``jackio.Ring.stats``), ``budget`` the latency budget
        measured at start-up, ``ahead`` the periods a block's answer is given."""
        comp = np.asarray(self.cycle_s) if self.cycle_s else np.zeros(1)
        counts = dict(self.counts)
        counts.update(xruns=ring['xruns'], late_drives=counts['late_drives'] + ring['late'],
                      dropped_cycles=ring['dropped'], cycles=ring['cycles'])
        out = {**counts, 'rate': self.rate, 'period': self.P,
               'cycle_ms_mean': round(1e-6 * ring['cycle_ns_sum'] / max(ring['cycles'], 1),
                                      4),
               'cycle_ms_max': round(1e-6 * ring['cycle_ns_max'], 4),
               'compute_ms_mean': round(1e3 * float(comp.mean()), 3),
               'compute_ms_max': round(1e3 * float(comp.max()), 3),
               'compute_periods': ahead,
               'period_ms': round(1e3 * self.P / self.rate, 3),
               'loop_latency_samples': budget['total'], 'latency_budget': budget,
               'telemetry_dropped': getattr(self, 'dropped', 0)}
        if self.round_trip_s:  # split mode: frame out to drive in
            r = np.asarray(self.round_trip_s)
            out.update(round_trip_ms_p50=round(1e3 * float(np.median(r)), 2),
                       round_trip_ms_p99=round(1e3 * float(np.percentile(r, 99)), 2),
                       round_trip_ms_max=round(1e3 * float(r.max()), 2),
                       round_trip_allowed_ms=round(1e3 * self.n_trip * self.P / self.rate, 2))
        return out


class AudioLoop(_Stream):
    """The audio node's process cycle over a :class:`~anc_core.host.ControllerHost`
    whose session has started: :meth:`cycle` turns a capture block (R + K, P) at the
    device rate into a playback block (K, P); where the frames are computed: see
    :class:`_Stream`.

    Builds leave the cycle: the host hands a controller over through :meth:`hand_over`
    (queued; the next frame requests the swap), and the runtime's measured models go to the
    ``builder`` thread (started by :meth:`start_builder`). Telemetry (frame, reference,
    error, drive) goes into a bounded deque that another thread drains (appends and pops
    of a deque are atomic: the cycle takes no lock)."""

    def __init__(self, host, device_rate: int, period: int, quality: str = 'low_latency',
                 telemetry: int = 256, source: str = 'jack', compute_s: float = 0.0):
        if host.session is None or host.rt is None:
            raise AudioError('the controller host has no session yet')
        if host.session.source != source:  # the runtime would refuse every frame
            raise AudioError(f'the session is {host.session.source!r}; the loop\'s frames '
                             f'would be from {source!r}')
        super().__init__(host.session, device_rate, period, quality, source, compute_s)
        self.host, self.rt = host, host.rt
        self.swaps: queue.SimpleQueue = queue.SimpleQueue()
        self.models: queue.SimpleQueue = queue.SimpleQueue()
        self.telemetry: collections.deque = collections.deque(maxlen=telemetry)
        self.builder = None
        self.host_lock = threading.Lock()  # the host's state: the builder, parameter changes
        self._drained, self.dropped = -1, 0  # the last frame drained; frames dropped
        host.schedule_hand_over(self.hand_over)  # built controllers land at a cycle

    def hand_over(self, ctrl, changed, warm, model=None, resume=False):
        self.swaps.put((ctrl, changed, warm, model, resume))

    def start_builder(self):
        """The thread that builds on measured models and collects slow builds."""
        def run():
            while not self.stop.is_set():
                try:
                    upd = self.models.get(timeout=0.05)
                except queue.Empty:
                    upd = None
                with self.host_lock:
                    if upd is not None:
                        self.host.on_model(upd)
                    self.host.poll()
        self.builder = threading.Thread(target=run, name='anc-audio-builder', daemon=True)
        self.builder.start()

    def drain(self) -> tuple[list, int]:
        """Telemetry for the publisher, out of the cycle: the frames (b, x, e, u) the ring
        holds, oldest first, and how many frames it dropped since the last drain (a
        consumer that stalls loses the oldest frames; the ring never grows)."""
        out = []
        while self.telemetry:
            out.append(self.telemetry.popleft())
        dropped = 0
        for b, *_ in out:
            dropped += b - self._drained - 1
            self._drained = b
        self.dropped += dropped
        return out, dropped

    def compute(self, c: int, cap: np.ndarray):
        """Cycle c's capture block: its whole frames through the runtime, their drives
        onto the playback timeline."""
        t0 = time.perf_counter()
        rt, now = self.rt, time.monotonic()
        for b, x, e in self._frames(cap):
            while not self.swaps.empty():
                rt.request_swap(*self.swaps.get_nowait())
            u = None
            rt.reference(b, x, self.src)
            for bb, ub in rt.step(now):
                if bb == b:
                    u = ub
                self._play(c, ub)
            rt.error(b, e, self.src)
            rt.step(now)
            upd = rt.take_model_update()
            if upd is not None:
                self.models.put(upd)
            self.telemetry.append((b, x, e, u))
        self.frame_s.append(time.perf_counter() - t0)


class SplitLoop(_Stream):
    """The audio node's cycle when a controller elsewhere (the controller node, over DDS)
    computes the drives: each frame goes out through ``send(b, x, e)`` as soon as a cycle
    completes it, and its drive (offered by :meth:`offer` from the subscription) goes onto
    the playback timeline ``round_trip_cycles`` cycles later: time for the round trip
    (``round_trip_s``, rounded up to whole periods), and that much more latency than the
    co-located loop's.

    A drive that has not come by then plays as a fade: the last sample played ramps to
    silence over that one frame (no step), and silence follows until drives come again
    (``missed_drives``). Drives pass :class:`~anc_core.runtime.DriveGate` (this session's
    token, one controller, finite, at most ``max_drive``); once none has been accepted for
    ``release_s``, the gate lets the next controller in (a restarted controller takes over
    without the audio node restarting).

    ``compute_s`` as :class:`_Stream`'s, -1 (COMPUTE_S) by default: the frames go out over
    DDS, which no realtime callback may wait for; 0 where :meth:`cycle` is called from a
    thread of its own (the audio node's, beside a :class:`~anc_audio.jackio.Ring`)."""

    def __init__(self, session, device_rate: int, period: int, send, max_drive: float,
                 quality: str = 'low_latency', compute_s: float = -1.0,
                 round_trip_s: float = -1.0, release_s: float = 1.0):
        from .runtime import DriveGate

        if compute_s < 0:
            compute_s = COMPUTE_S
        super().__init__(session, device_rate, period, quality, session.source, compute_s)
        self.send = send
        self.n_trip = trip_periods(self.fs, self.rate, self.P, self.N, round_trip_s)
        self.gate = DriveGate(max_drive, session.source)
        self.release = max(int(math.ceil(release_s * self.fs / self.N)), 1)
        self.lock = threading.Lock()
        self.drives: dict[int, np.ndarray] = {}
        self.waiting: collections.deque = collections.deque()  # (frame, its cycle) sent
        self.next_play = 0  # the next frame whose drive goes onto the timeline
        self.last_accepted = -1  # the frame of the last drive played
        self.last = np.zeros(self.K)  # the last drive sample played
        self.counts.update(missed_drives=0, rejected_drives=0, controllers=0)
        self.seen: list[str] = []  # the controllers whose drives were let in, in order
        self.sent_at: dict[int, float] = {}  # frame -> when it went out

    def offer(self, b: int, u: np.ndarray, token: str) -> str:
        """A drive for frame b from the wire: '' when accepted, else why not (counted)."""
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (self.K, self.N):
            why = f'a drive of shape {u.shape}; expected ({self.K}, {self.N})'
        else:
            why = self.gate.offer(b, u, token, self.b)
            if not why and self.gate.controller not in self.seen:
                self.seen.append(self.gate.controller)  # one more has taken over
                self.counts['controllers'] = len(self.seen)
        with self.lock:
            sent = self.sent_at.pop(b, None)
            if sent is not None:
                self.round_trip_s.append(time.perf_counter() - sent)
            if not why and b in self.drives:
                why = f'a second drive for frame {b}'
            if not why and b < self.next_play:
                why = f'drive for frame {b} came after it had to play'
            if why:
                self.counts['rejected_drives'] += 1
                return why
            self.drives[b] = u
        return ''

    def compute(self, c: int, cap: np.ndarray):
        t0 = time.perf_counter()
        for b, x, e in self._frames(cap):
            with self.lock:
                self.sent_at[b] = time.perf_counter()
                if len(self.sent_at) > 4 * self.release:  # never answered: forget them
                    for k in sorted(self.sent_at)[:len(self.sent_at) // 2]:
                        self.sent_at.pop(k)
            self.send(b, x, e)
            self.waiting.append((b, c))
        while self.waiting and self.waiting[0][1] + self.n_trip <= c:
            j, _ = self.waiting.popleft()
            with self.lock:
                u = self.drives.pop(j, None)
                for old in [k for k in self.drives if k < j]:
                    self.drives.pop(old)
                self.next_play = j + 1
            if u is None:
                if self.seen:  # a controller has been driving: this drive is missing
                    self.counts['missed_drives'] += 1
                ramp = np.linspace(1.0, 0.0, self.N + 1)[1:]
                u = self.last[:, None] * ramp[None, :]
                if self.gate.controller is not None and j - self.last_accepted >= \
                        self.release:
                    self.gate.controller = None  # gone: the next one may take over
            else:
                self.last_accepted = j
            self.last = u[:, -1].copy()
            self._play(c, u)
        self.frame_s.append(time.perf_counter() - t0)



class _Echo(_Stream):
    """A loop whose controller plays its reference back at once (``trip`` cycles later,
    as a split loop would): what :func:`measure_loop` runs."""

    def __init__(self, session, device_rate, period, quality, compute_periods: int,
                 trip: int):
        super().__init__(session, device_rate, period, quality, '', 0.0)
        self.n_compute, self.n_trip = int(compute_periods), int(trip)
        self.waiting: collections.deque = collections.deque()

    def compute(self, c: int, cap: np.ndarray):
        for _, x, _ in self._frames(cap):
            self.waiting.append((x, c))
        while self.waiting and self.waiting[0][1] + self.n_trip <= c:
            x, _ = self.waiting.popleft()
            self._play(c, np.repeat(x[:1], self.K, axis=0))


def measure_loop(fs: int, device_rate: int, period: int, N: int,
                 quality: str = 'low_latency', compute_periods: int = 0,
                 trip_periods: int = 0, seconds: float = 3.0, seed: int = 0) -> float:
    """The loop's latency in control samples, as :func:`measure_delay` measures the
    converters: white noise band-limited to 0.35 fs at a reference port of a loop with
    these settings whose controller plays it back; the lag of the cross-correlation peak
    between the capture and the playback, plus the output period (a cycle's playback
    leaves after its capture: JACK plays a client's output a period on)."""
    from .session import SessionConfig

    s = SessionConfig(fs=fs, K=1, R=1, N=N, paths='', paths_name='echo',
                      paths_sha256='0' * 64, mode='realtime')
    loop = _Echo(s, device_rate, period, quality, compute_periods, trip_periods)
    n = int(seconds * device_rate) // period * period
    rng = np.random.default_rng(seed)
    x = scipy.signal.sosfilt(scipy.signal.butter(8, 0.35 * fs, fs=device_rate,
                                                 output='sos'), rng.standard_normal(n))
    cap = np.vstack([x, np.zeros(n)])
    out = []
    for i in range(0, n, period):
        out.append(loop.cycle(cap[:, i:i + period]))
        loop.compute_pending()  # in time for the next cycle
    y = np.concatenate(out, axis=1)[0]
    return float((_peak_lag(x[:len(y)], y) + period) * fs / device_rate)


class JackPlant:
    """The JACK plant: a path set's plant behind a sound card's ports. :meth:`cycle`
    takes the loudspeakers' block (K, P) at the device rate and returns the microphones'
    (R reference + K error, P): the drives go down to the set's rate (the plant's ADC),
    through the secondary paths, onto the disturbance of the noise it plays, and the
    reference and error signals come up to the device rate (its DAC). It knows the truth:
    the disturbance and the error at every sample, so it reports NR itself, and applies a
    ``secondary_change`` (plant.CHANGE_FORMS) at the sample it names. ``loudspeaker``: its
    loudspeakers' curve (:mod:`anc_core.loudspeaker`), placed at the set's required drive
    for the level of the noise it plays; a controller behind the ports is told nothing of
    it, as on a real stack."""

    def __init__(self, ps: PathSet, device_rate: int, period: int, noise_kind: str = 'white',
                 seed: int = 0, eta_db: float = -40.0, secondary_change: str = '',
                 quality: str = 'low_latency', keep_s: float = 600.0, loudspeaker: str = ''):
        from . import loudspeaker as ls_mod

        self.ps, self.rate, self.P = ps, int(device_rate), int(period)
        self.K, self.R, self.fs = ps.K, ps.R, ps.fs
        self.change = plant.parse_secondary_change(secondary_change, ps)
        # the next block of noise drawn in a worker thread: no stall at a block edge
        self.signals = plant.SignalStream(ps, noise_kind, seed, eta_db, prefetch=True)
        self.signals.frame(0, 1)  # the first block drawn now: its kernels load before a cycle
        self.loudspeaker = ls_mod.parse(loudspeaker)
        if not self.loudspeaker.linear and self.loudspeaker.absolute is None:
            rms = np.sqrt(np.mean(self.signals.x ** 2, axis=1))
            self.loudspeaker = self.loudspeaker.resolved(ls_mod.reference_drive(ps, rms))
        self.plant = plant.Plant(ps, self.change.S.shape[2] if self.change else 0,
                                 self.loudspeaker)
        self.quality = quality
        self.down = Bridge(self.rate, self.fs, self.K, quality)
        self.up = Bridge(self.fs, self.rate, self.R + self.K, quality)
        self.n = 0  # control samples played
        # silence first, as much as keeps each cycle's block whole: the converter gives a
        # period's worth of samples give or take a control sample's
        self.prefill = 3 * math.ceil(self.rate / self.fs)
        self.outq = np.zeros((self.R + self.K, self.prefill))
        self.short = 0  # cycles whose block came out short (padded with silence)
        # the span of samples the loudspeakers played in (louder than SILENCE: the
        # resampler's decay after the last drive is not playing)
        self.driven: list = [None, None]
        self.keep = int(keep_s * self.fs)
        self.d: list[np.ndarray] = []
        self.e: list[np.ndarray] = []
        self.u: list[np.ndarray] = []
        self.changed = False
        # each time the loudspeakers fell silent after playing: (wall clock, sample); the
        # clock is the block's own where the caller knows it (a block answered late)
        self.silences: collections.deque = collections.deque(maxlen=100)
        self.clock = time.time
        self._playing, self.peak = False, 0.0

    def cycle(self, speakers: np.ndarray) -> np.ndarray:
        u = self.down(np.asarray(speakers, dtype=np.float64).reshape(self.K, self.P))
        m = u.shape[1]
        if m:
            if self.change is not None and not self.changed and \
                    self.n + m > self.change.n0:
                self.plant.change_secondary(self.change.S)
                self.changed = True
            x, d, eta = self.signals.frame(self.n, m)
            e = self.plant.error(u, d, eta)
            peak = float(np.max(np.abs(u))) if m else 0.0
            self.peak = max(self.peak, peak)
            if peak > SILENCE * self.peak:  # playing: not the converters' decay after a stop
                if self.driven[0] is None:
                    self.driven[0] = self.n
                self.driven[1] = self.n + m
                self._playing = True
            elif self._playing:  # 100 dB below the loudest: the converters' decay
                self._playing = False
                self.silences.append((self.clock(), self.n))
            self.n += m
            if self.n <= self.keep:
                self.d.append(d)
                self.e.append(e)
                self.u.append(u)
            self.outq = np.concatenate([self.outq, self.up(np.vstack([x, e]))], axis=1)
        out = np.zeros((self.R + self.K, self.P))
        n = min(self.P, self.outq.shape[1])
        out[:, :n] = self.outq[:, :n]
        self.outq = self.outq[:, n:]
        self.short += n < self.P
        return out

    def close(self):
        """Stop drawing noise ahead."""
        self.signals.close()

    def played(self) -> np.ndarray:
        """The drives of the kept samples (K, n), as the loudspeakers got them."""
        return np.hstack(self.u) if self.u else np.zeros((self.K, 0))

    def latency(self) -> float:
        """What the plant adds to the loop (its converters and the silence queued first),
        in samples at the set's rate: a real cabin's DAC and ADC."""
        return round(measure_delay(self.fs, self.rate, self.quality, block=self.P)
                     + self.prefill * self.fs / self.rate, 2)

    def recorded(self) -> tuple[np.ndarray, np.ndarray]:
        """(d, e) at the control rate, (K, n) each, since the start."""
        if not self.d:
            return np.zeros((self.K, 0)), np.zeros((self.K, 0))
        return np.concatenate(self.d, axis=1), np.concatenate(self.e, axis=1)

    def nr_window(self, tail: float = 0.1) -> tuple[int, int] | None:
        """The samples [a, b) the reported NR is over: the last ``tail`` of the whole
        seconds in which the loudspeakers played, the second they stopped in excluded
        (before the controller connects the error is the disturbance; while it stops its
        last drives no longer fit the noise), so that the NR is over the same seconds as
        the per-second NR; the last ``tail`` of the span where that leaves less than two
        seconds; None before they played."""
        a, b = self.driven
        if a is None or b - a < 10:
            return None
        fs = self.fs
        b = min(b, self.recorded()[0].shape[1])
        s0, s1 = -(-a // fs), b // fs - 1
        if s1 - s0 < 2:
            return b - max(int(round((b - a) * tail)), 1), b
        n = max(int(round((s1 - s0) * tail)), 1)
        return (s1 - n) * fs, s1 * fs

    def nr_db(self, tail: float = 0.1) -> np.ndarray | None:
        """NR per mic over :meth:`nr_window`; None before the loudspeakers played."""
        w = self.nr_window(tail)
        if w is None:
            return None
        d, e = self.recorded()
        return metrics.nr_db(d[:, w[0]:w[1]], e[:, w[0]:w[1]], 1.0)


def run_closed(cab: JackPlant, loop: AudioLoop, seconds: float, ring_periods: int = 0):
    """The cabin and the audio loop on one stream in this thread, a period apart (as JACK
    breaks their feedback loop), for ``seconds``, the loop's frames computed after each
    cycle (in time for the next); each one's output ``ring_periods`` cycles later besides
    (JACK clients whose cycle hands the blocks to a thread, as anc_audio's and anc_jack_plant's
    do: 1). Then the loop's builder, its host and the plant are stopped."""
    loop.start_builder()
    spk = np.zeros((cab.K, cab.P))
    mics_q = collections.deque(np.zeros((ring_periods, cab.R + cab.K, cab.P)))
    spk_q = collections.deque(np.zeros((ring_periods, cab.K, cab.P)))
    try:
        for _ in range(int(seconds * cab.rate / cab.P)):
            mics_q.append(cab.cycle(spk))
            spk_q.append(loop.cycle(mics_q.popleft()))
            loop.compute_pending()  # a compute thread that is always in time
            spk = spk_q.popleft()
    finally:
        loop.stop.set()
        loop.host.close()
        cab.close()
