"""The simulator's session without ROS: frames by index, drives accepted by rule.

``SimRuntime`` is what ``anc_sim`` runs (the node only moves frames on and off the wire):

- ``start(b) -> (x_b, d_b)``: the reference (and the disturbance without control) of
  frame b, drawn block by block from the session's seed;
- ``offer(b, u, token) -> reason``: a drive frame from the wire, accepted or refused with
  the reason (another session or controller, outside the window around the frame in
  flight, a duplicate, NaN/Inf, a magnitude above ``max_drive``); accepted drives wait in a
  bounded table;
- ``take(b) -> u or None``: the drive of frame b when it has to play (older ones dropped
  and counted late);
- ``finish(b, u) -> e_b``: e = d + S * f(u) + eta through the plant (its loudspeakers'
  curve f from ``session.loudspeaker``, its secondary paths changing at the frame of
  ``session.secondary_change``, when there is one);
- ``FrameClock``: the wall-clock ticks of a realtime session, which slip when the simulator
  itself oversleeps a tick.

Memory does not grow with the session: the signals are drawn in blocks of
``BLOCK_S`` seconds (a session up to that long is one block, the same samples as
``plant.make_signals``), the report's NR comes from running sums, and the signals
themselves are kept only for ``save`` (the whole session, or the last ``window_s`` of an
endless one).
"""

from __future__ import annotations

import collections
import json
import threading

import numpy as np

from . import controllers, loudspeaker, plant
from .paths import PathSet
from .runtime import DriveGate
from .session import SessionConfig

WINDOW_S = 600.0  # an endless session keeps this much for its report and save
NAMES = ('x', 'd', 'eta', 'u', 'e')


class FrameClock:
    """The ticks of a realtime session: tick b is due at ``t0 + b * period``, plus the
    slips so far.

    The simulator stands for the cabin's audio interface, whose clock does not stop when the
    simulator's process does. When the simulator wakes for a tick more than one period late
    (its own process was descheduled, or held the interpreter), the clock slips by that
    lateness, and the slip is counted. Without the slip it would play the ticks it overslept
    back to back, each with no time left for its drive: one 30-ms stall of the simulator
    cost 6 deadline misses that way. A late controller is not excused: its drive must still
    arrive before the next tick of the (slipped) clock. ``slip=False`` keeps the strict
    schedule.
    """

    def __init__(self, period: float, t0: float, slip: bool = True):
        self.period, self.t0, self.slip = float(period), float(t0), bool(slip)
        self.slips = 0
        self.slipped_s = 0.0

    def due(self, b: int) -> float:
        return self.t0 + b * self.period

    def woke(self, b: int, now: float) -> bool:
        """The simulator woke for tick b at ``now``: True when the clock slipped."""
        lag = now - self.due(b)
        if self.slip and lag > self.period:
            self.t0 += lag
            self.slips += 1
            self.slipped_s += lag
            return True
        return False


class SimRuntime:
    """One simulated session. ``session.reference_rms`` is measured here (it is the first
    block's level) and the completed config is ``self.session``."""

    def __init__(self, session: SessionConfig, ps: PathSet, max_drive: float = 0.0,
                 keep_signals: bool = False, window_s: float = WINDOW_S,
                 max_timeouts: int = 3, signals: plant.Signals | None = None):
        if (ps.fs, ps.K, ps.R) != (session.fs, session.K, session.R):
            raise ValueError(f'path set {ps.name!r} ({ps.fs} Hz, K {ps.K}, R {ps.R}) does '
                             f'not fit the session ({session.fs} Hz, K {session.K}, '
                             f'R {session.R})')
        self.ps, self.N, self.K, self.R, self.fs = ps, session.N, ps.K, ps.R, ps.fs
        if signals is not None:  # given signals (a bag, anc rerun): whole frames of them
            self.stream = _Given(signals)
            self.nframes: int | None = signals.x.shape[1] // self.N
            keep = self.nframes if keep_signals else 0
        elif session.seconds > 0:
            switch = plant.parse_scenario(session.scenario, self.fs)
            n = int(round(session.seconds * self.fs))
            self.nframes = -(-n // self.N)
            # prefetch: the next 120-s block is drawn in a worker thread, so that a
            # wall-clock session never waits 30-50 ms for it at a block edge
            self.stream = plant.SignalStream(
                ps, session.noise, session.seed, _eta_db(session), switch=switch,
                block=min(self.nframes * self.N, plant.block_samples(self.fs)),
                prefetch=True, total=self.nframes * self.N)
            keep = self.nframes if keep_signals else 0
        else:
            self.nframes = None
            self.stream = plant.SignalStream(ps, session.noise, session.seed,
                                             _eta_db(session),
                                             switch=plant.parse_scenario(session.scenario,
                                                                         self.fs),
                                             prefetch=True)
            keep = int(window_s * self.fs / self.N) if keep_signals else 0
        # NR over the last 10 % of the samples, as metrics.nr_db on the whole session
        self.tail_from = None if self.nframes is None else \
            int(round(self.nframes * self.N * 0.9))
        self.stream.frame(0, self.N)  # draws the first block
        rms = np.sqrt(np.mean(self.stream.x ** 2, axis=1))
        given = {**session.to_dict(), 'reference_rms': [float(v) for v in rms]}
        # the loudspeakers' curve sits at the drive level this session needs (u_ref, stated
        # in the config so that the controller and a bag know it)
        ls = loudspeaker.for_session(SessionConfig.from_dict(given), ps)
        if ls.u_ref is not None:
            given['loudspeaker_u_ref'] = ls.u_ref
        self.session = SessionConfig.from_dict(given)
        self.loudspeaker = ls
        # the plant's secondary paths change at a frame boundary (the first frame that
        # starts at or after the change's sample)
        self.change = plant.parse_secondary_change(session.secondary_change, ps)
        self.plant = plant.Plant(ps, self.change.S.shape[2] if self.change else 0, ls)
        self.changed = False
        self.plant.error(np.zeros((self.K, self.N)), np.zeros((self.K, self.N)))  # warm-up
        self.plant.reset()
        self.limit = float(max_drive) or 100 * controllers.default_output_limit(
            ps, controllers.reference_level(self.session.reference_rms))
        self.gate = DriveGate(self.limit, self.session.source)
        self.lock = threading.Lock()  # offer() runs on the executor, take() on the clock
        self.drives: dict[int, np.ndarray] = {}
        self.counts = {'frames': 0, 'drive_timeouts': 0, 'deadline_misses': 0,
                       'malformed_drives': 0, 'late_drives': 0, 'rejected_drives': 0,
                       'clock_slips': 0}
        self.in_flight = 0
        self.current = None
        self.max_timeouts = int(max_timeouts)
        self.timeouts_in_a_row = 0
        self.missed: list[int] = []  # the first deadline-missed frames, for the report
        self.rec = collections.deque(maxlen=keep) if keep else None
        self.dd = np.zeros(self.K)  # sums of d^2 and e^2 over the report's tail
        self.ee = np.zeros(self.K)
        self.tail_n = 0
        window = max(int(window_s * self.fs / self.N), 1)
        # per-frame powers of the last window: the NR of an endless session, or of one
        # stopped before its tail
        self.frame_power = np.zeros((window, 2, self.K))  # a ring: frame b at b % window
        self.powered = 0  # frames in it

    # -- the frame cycle ---------------------------------------------------------------------
    def frames(self, first: int = 0, extra: int = 0):
        import itertools
        return itertools.count(first) if self.nframes is None else \
            range(first, self.nframes + extra)

    def start(self, b: int):
        """Frame b goes in flight: returns its reference x_b (R, N) and disturbance d_b."""
        self.in_flight = b
        self.current = self.stream.frame(b * self.N, self.N)
        return self.current[0], self.current[1]

    def offer(self, b: int, u: np.ndarray, token: str) -> str:
        """A drive for frame b from the wire: '' when accepted, else why not (counted)."""
        why = self.gate.offer(b, u, token, self.in_flight)
        with self.lock:
            if not why and b in self.drives:
                why = f'a second drive for frame {b}'
            if why:
                self.counts['rejected_drives'] += 1
                return why
            self.drives[b] = np.array(u, dtype=np.float64)
        return ''

    def malformed(self):
        self.counts['malformed_drives'] += 1

    def has(self, b: int) -> bool:
        return b in self.drives

    def take(self, b: int, late_counts: bool = False) -> np.ndarray | None:
        """The drive of frame b or None; drives of earlier frames are dropped (counted as
        late when ``late_counts``)."""
        with self.lock:
            u = self.drives.pop(b, None)
            for old in [k for k in self.drives if k < b]:
                self.drives.pop(old)
                if late_counts:
                    self.counts['late_drives'] += 1
        return u

    def silence(self) -> np.ndarray:
        return np.zeros((self.K, self.N))

    def lockstep_drive(self, b: int, controller_gone: bool = False):
        """Lockstep, once the wait for drive b is over: (u, verdict). verdict '' = the
        controller's drive; 'timeout' = silence, counted; 'vanished' = the controller is
        gone (``controller_gone``: no publisher matched, or ``max_timeouts`` timeouts in a
        row): u is None and the session ends."""
        u = self.take(b)
        if u is not None:
            self.timeouts_in_a_row = 0
            return u, ''
        self.counts['drive_timeouts'] += 1
        self.timeouts_in_a_row += 1
        if controller_gone or self.timeouts_in_a_row >= self.max_timeouts:
            return None, 'vanished'
        return self.silence(), 'timeout'

    def realtime_drive(self, j: int):
        """Realtime, when a frame must play with the drive computed for frame j (j < 0:
        before the first): (u, missed); a missing drive is silence and a deadline miss."""
        u = self.take(j, late_counts=True) if j >= 0 else None
        if u is not None:
            return u, False
        if j >= 0:
            self.counts['deadline_misses'] += 1
            if len(self.missed) < 20:
                self.missed.append(j)
        return self.silence(), j >= 0

    def finish(self, b: int, u: np.ndarray) -> np.ndarray:
        """Play drive u for the frame in flight (b): returns the error frame e_b."""
        x, d, eta = self.current
        if self.change is not None and not self.changed and b >= self.change.frame(self.N):
            self.plant.change_secondary(self.change.S)
            self.changed = True
        e = self.plant.error(u, d, eta)
        if self.rec is not None:
            self.rec.append((x, d, eta, np.asarray(u, dtype=np.float64), e))
        if self.tail_from is not None:
            a = max(self.tail_from - b * self.N, 0)
            if a < self.N:
                self.dd += np.sum(d[:, a:] ** 2, axis=1)
                self.ee += np.sum(e[:, a:] ** 2, axis=1)
                self.tail_n += self.N - a
        ring = self.frame_power
        ring[b % len(ring), 0] = np.einsum('kn,kn->k', d, d)
        ring[b % len(ring), 1] = np.einsum('kn,kn->k', e, e)
        self.powered = min(self.powered + 1, len(ring))
        self.counts['frames'] = b + 1
        return e

    def secondary_at(self, b: int) -> np.ndarray:
        """The plant's secondary paths while frame b plays (the truth: for metrics only)."""
        if self.change is not None and b >= self.change.frame(self.N):
            return self.change.S
        return self.ps.secondary

    # -- the report --------------------------------------------------------------------------
    def nr_db(self) -> np.ndarray | None:
        """Per-mic NR over the last 10 % of the session; of the frames in the kept window
        when the session is endless or was stopped before its last 10 %. None before any
        frame."""
        if self.tail_n:
            dd, ee = self.dd, self.ee
        else:
            if not self.powered:
                return None
            last = self.counts['frames'] - 1  # the newest frame; the ring is in frame order
            idx = (last - np.arange(self.powered)[::-1]) % len(self.frame_power)
            p = self.frame_power[idx][int(round(self.powered * 0.9)):]
            dd, ee = p[:, 0].sum(axis=0), p[:, 1].sum(axis=0)
        with np.errstate(divide='ignore'):
            return 10 * np.log10(dd) - 10 * np.log10(ee)

    def recorded(self) -> dict[str, np.ndarray]:
        if not self.rec:
            return {k: np.zeros((self.R if k == 'x' else self.K, 0)) for k in NAMES}
        return {k: np.hstack([f[i] for f in self.rec]) for i, k in enumerate(NAMES)}

    def close(self):
        """Stop drawing signals ahead (the session is over)."""
        self.stream.close()

    def save(self, path: str):
        """x, d, eta, u, e of the kept frames (.npz), with the session and the counters."""
        kept = len(self.rec) if self.rec is not None else 0
        np.savez(path, **self.recorded(), fs=np.int64(self.fs),
                 first_sample=np.int64((self.counts['frames'] - kept) * self.N),
                 config=np.array(self.session.to_json()),
                 counts=np.array(json.dumps(self.counts)))


def _eta_db(session: SessionConfig) -> float:
    return -np.inf if session.eta_db <= -200 else session.eta_db


class _Given:
    """Signals given in full, served frame by frame like a SignalStream."""

    def __init__(self, sig: plant.Signals):
        self.x = np.asarray(sig.x, dtype=np.float64)
        self.d = np.asarray(sig.d, dtype=np.float64)
        self.eta = np.asarray(sig.eta, dtype=np.float64)

    def frame(self, start: int, N: int):
        sl = slice(start, start + N)
        return self.x[:, sl], self.d[:, sl], self.eta[:, sl]

    def close(self):
        pass
