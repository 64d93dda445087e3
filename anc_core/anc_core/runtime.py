"""The session runtime, without ROS: the controller's frame state machine and the
simulator's acceptance of drives. The controller node, the simulator node and the offline
engine's guarded runs drive these classes; what they decide (which frame is driven next,
which frame is accepted, when a swap lands, when the guard trips) is decided here only.

ControllerRuntime, per frame b of N samples:
  * a reference frame x_b is accepted when it comes from the session's source (the token
    after '@' in the frame_id; the first one seen is locked), is not older than the next
    frame to drive, and is less than ``window`` frames ahead of it. Everything else is
    rejected and counted, and never moves the frame clock;
  * drive b is computed when x_b is here and error b - 1 has been adapted on (or its
    update skipped, see below): so lockstep results do not depend on arrival order;
  * realtime: a drive must reach the player within the session's I/O latency
    (``io_latency``: L = io_latency // N frames). Once reference b' has come, the drives of
    frames up to b' - 1 - L can no longer play: a controller that is behind drops those
    frames (not driven, counted, a ``Dropped`` event) and answers the oldest frame that
    still can, so it never builds a backlog of late drives;
  * error b is accepted for the frame just driven only (realtime: or for a frame whose
    reference waits to be driven: a controller behind finds it there); a missing error
    frame is skipped
    (and counted) once a newer reference has waited ``error_wait_s`` (lockstep) or 30 % of a
    frame (realtime);
  * swaps requested between frames land at the next drive (warm: the weights carry over);
  * drives are scaled by the enable gain (a linear fade, no step) and clipped to
    ``output_limit``; while the gain is below 1 the controller holds (no updates);
  * the guard trips on NaN/Inf drives, on a drive RMS above the output limit, on an error
    power ``guard_db`` above the pre-control level in one frame, and on a smoothed error
    power above the pre-control level for ``louder_s``. The pre-control level is the
    disturbance power when /anc/disturbance is there, otherwise the error power of frames
    driven with silence (the first one, muted ones), averaged over time, not frames: the
    mean of everything seen for its first LEVEL_S, an exponential average of LEVEL_S after
    (so a frame of one sample before the primary path's onset does not set it near zero);
    the one-frame criterion waits for LEVEL_MIN_S of it. A trip mutes the next drive and resets
    the controller; a trip within ``backoff_window_s`` of the previous one halves the step
    (``BackOff``), and after ``max_backoffs`` halvings the next trip holds the drive muted
    (``Hold``) until a new controller is swapped in. So a diverging step leaves the cabin
    louder than no control for at most (max_backoffs + 2) x (louder_s + one frame) with the
    slow criterion, and (max_backoffs + 2) frames with the fast one.

Time is an input (``now``, seconds on any monotonic clock); nothing here sleeps or spins.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from collections.abc import Callable

import numpy as np

from . import fields
from .controllers import Controller, ControllerConfig, ControllerError
from .session import (
    BackOff,
    Dropped,
    Event,
    Fade,
    Gap,
    GuardTrip,
    Hold,
    Rejected,
    SessionConfig,
    Skipped,
    Swap,
)

PRIME_SAMPLES = 1024  # reference history handed to a controller swapped in cold
# A hand-over (a controller trained on a measured model lands while the fallback drives):
# the new controller first adapts beside it on the model's prediction of its own error,
# and takes over once that is within HANDOVER_MARGIN_DB of the error the cabin has, or
# has stopped falling (by less than HANDOVER_PLATEAU_DB over the last HANDOVER_MIN_S):
# at least HANDOVER_MIN_S, at most HANDOVER_MAX_S of session.
HANDOVER_MIN_S = 1.0
HANDOVER_MAX_S = 10.0
HANDOVER_MARGIN_DB = 1.0
HANDOVER_PLATEAU_DB = 0.3
RESYNC = 8  # consecutive far-ahead frames from the session's source that move the clock


def split_frame_id(frame_id: str) -> tuple[str, str]:
    """'reference@TOKEN' -> ('reference', 'TOKEN'); no '@' -> (frame_id, '')."""
    name, _, token = str(frame_id).partition('@')
    return name, token


# The pre-control level's memory (the old per-frame weight of 0.01 at frame 32, 2 kHz) and
# how much of it the one-frame criterion waits for (a frame of the default lockstep size)
LEVEL_S = 1.6
LEVEL_MIN_S = 0.016


@dataclasses.dataclass(frozen=True)
class GuardConfig:
    guard_db: float = 30.0
    louder_db: float = 1.0
    louder_s: float = 2.0
    backoff_window_s: float = 10.0
    max_backoffs: int = 4

    def __post_init__(self):
        fields.within(self, 'guard_db', 0, 200, ' dB')
        fields.within(self, 'louder_db', 0, 60, ' dB')
        fields.above(self, ('louder_s',), finite=True)
        fields.at_least(self, ('backoff_window_s',), 0, finite=True)
        fields.int_at_least(self, 'max_backoffs', 0, integral=True)

    def louder_bound_s(self, period_s: float) -> float:
        """The longest time a diverging controller can keep the cabin louder than no
        control (slow criterion), before the runtime holds it muted."""
        return (self.max_backoffs + 2) * (self.louder_s + period_s)


@dataclasses.dataclass
class Metric:
    frame: int
    error_db: np.ndarray  # (K,)
    nr_db: np.ndarray | None  # (K,), None without the disturbance


class ControllerRuntime:
    """The controller side of a session (see the module docstring)."""

    def __init__(self, session: SessionConfig, ctrl: Controller | None, output_limit: float,
                 guard: GuardConfig = GuardConfig(), window: int = 64,
                 error_wait_s: float = 2.0,
                 build: Callable[[str, ControllerConfig], Controller] | None = None,
                 selfcal=None):
        if not (math.isfinite(output_limit) and output_limit > 0):
            raise ControllerError(f'output_limit must be > 0, got {output_limit!r}')
        self.s = session
        self.ctrl = ctrl
        self.output_limit = float(output_limit)
        self.guard = guard
        self.window = int(window)
        self.error_wait_s = float(error_wait_s)
        self.build = build  # (algorithm, config) -> a fresh controller, for back-offs
        # anc_core.identify.SelfCal: the controller measures its secondary paths (aux noise
        # on the drives, a model fitted on what was sent and heard); None = a given model
        self.selfcal = selfcal
        self.sent: dict[int, tuple[np.ndarray, np.ndarray, bool]] = {}  # b -> (x, u, ctl)
        self.model_update = None
        self.parked: dict[str, tuple] = {}  # name -> (state, tau) of a kind swapped out
        self.recent: collections.deque = collections.deque()  # the last reference frames
        self.recent_n = 0
        self.realtime = session.mode == 'realtime'
        self.next_drive = 0
        self.ahead: list[int] = []
        self.expect = None  # the frame driven and not yet closed
        self.expect_adapts = True  # False when the controller was reset after that drive
        self.refs: dict[int, np.ndarray] = {}
        self.errors: dict[int, np.ndarray] = {}
        self.dpow: dict[int, np.ndarray] = {}
        self.epow: dict[int, np.ndarray] = {}
        self.source = session.source or None  # the locked source token
        self.wait_since: float | None = None
        self.pending: tuple[Controller, set, bool, object] | None = None
        self.handover: _HandOver | None = None  # a controller adapting beside the driver
        self.events: list[Event] = []
        self.metrics: list[Metric] = []
        self.mute_next = False
        self.held = False
        self.gain = 1.0
        self.silent = False  # once faded to 0, nothing plays (the aux noise neither)
        self.gain_target = 1.0
        self.gain_step = 0.0
        self.d_level: np.ndarray | None = None
        self.d_seen = 0  # samples of disturbance in d_level
        self.zero_level: np.ndarray | None = None
        self.zero_frames = 0
        self.zero_seen = 0  # samples of silent-drive error in zero_level
        self.smooth: np.ndarray | None = None
        self.louder_frames = 0
        self.last_trip_t: float | None = None
        self.backoffs = 0
        self.zero_drive = {}  # frame -> its drive was silence
        self.stats = {'frames': 0, 'adapted': 0, 'skipped_updates': 0, 'guard_trips': 0,
                      'back_offs': 0, 'late_frames': 0, 'gaps': 0, 'dropped': 0,
                      'rejected': 0,
                      'swaps': 0}

    # -- inputs --------------------------------------------------------------------------
    def _accept_source(self, topic: str, b: int, token: str) -> bool:
        if self.source is None and token:
            self.source = token  # a session that announced no token: the first one seen
        if self.source is not None and token != self.source:
            self._reject(topic, b, f'from another source ({token!r}; the session is '
                                   f'{self.source!r})')
            return False
        return True

    def _reject(self, topic: str, b: int, reason: str):
        self.stats['rejected'] += 1
        self.events.append(Rejected(b, topic, reason))

    def malformed(self, topic: str, reason: str):
        """A frame that could not be decoded (its index is not trusted)."""
        self._reject(topic, -1, reason)

    def reference(self, b: int, x: np.ndarray, token: str = '') -> bool:
        if not self._accept_source('reference', b, token):
            return False
        if b < self.next_drive:
            self._reject('reference', b, f'older than the next frame ({self.next_drive})')
            return False
        if b >= self.next_drive + self.window:
            # Far ahead: rejected, unless the source keeps counting from there (RESYNC
            # consecutive frames and none in the window meanwhile: this controller fell
            # behind the session clock: it joined a running session, or stalled in
            # realtime) -> a gap to it.
            self.ahead = self.ahead[-(RESYNC - 1):] + [b]
            if len(self.ahead) == RESYNC and self.ahead == list(
                    range(self.ahead[0], self.ahead[0] + RESYNC)):
                self.ahead = []
                self.stats['gaps'] += 1
                self.events.append(Gap(self.next_drive, b - self.next_drive))
                self.refs.clear()
                if self.expect is not None:
                    self._skip(self.expect, 'resynchronized to the session clock')
                self.next_drive = b
            else:
                self._reject('reference', b, f'{b - self.next_drive} frames ahead of the '
                                             f'next frame ({self.next_drive}); the window '
                                             f'is {self.window}')
                return False
        if b in self.refs:
            self._reject('reference', b, 'duplicate')
            return False
        self.refs[b] = x
        self.ahead = []  # the session clock is here: far-ahead stamps are strays
        return True

    def error(self, b: int, e: np.ndarray, token: str = '') -> bool:
        if not self._accept_source('error', b, token):
            return False
        if self.realtime and b in self.refs and b not in self.errors:
            self.errors[b] = e  # behind: its reference waits to be driven, and so does it
            return True
        if self.expect is None or b != self.expect:
            if self.expect is not None and b > self.expect or \
                    self.expect is None and b >= self.next_drive:
                self._reject('error', b, 'for a frame that was not driven yet')
                return False
            self.stats['late_frames'] += 1
            return False
        if b in self.errors:
            self._reject('error', b, 'duplicate')
            return False
        self.errors[b] = e
        return True

    def disturbance(self, b: int, d: np.ndarray, token: str = '') -> bool:
        if not self._accept_source('disturbance', b, token):
            return False
        if b >= self.next_drive + self.window:
            self._reject('disturbance', b, 'too far ahead')
            return False
        p = np.mean(d ** 2, axis=1)
        self.dpow[b] = p
        self.d_level, self.d_seen = self._level(self.d_level, self.d_seen, p, d.shape[1])
        for old in [k for k in self.dpow if k < b - 64]:
            del self.dpow[old]
        self._emit_metric(b)
        return True

    # -- control requests ----------------------------------------------------------------
    def request_swap(self, ctrl: Controller, changed: set | frozenset = frozenset(),
                     warm: bool = False, model=None, resume: bool = False,
                     handover: bool = False):
        """``ctrl`` takes over at the next drive (``warm``: with the current weights);
        ``model``: the identified path set it was built on (the self-calibration tracks
        against it from then on); ``resume``: a cold controller of a kind that ran before
        takes back the weights it had when it was swapped out (see ``parked``);
        ``handover`` (implied by ``model``): a cold decoupled controller replacing a
        linear one first adapts beside it, on the secondary-path model's prediction of the
        error it would give, and takes over once that is as low as the cabin's (see
        ``HANDOVER_*``): no dip at the swap."""
        self.handover = None  # a newer request supersedes one adapting beside
        self.pending = (ctrl, set(changed), bool(warm), model, bool(resume), bool(handover))

    def take_model_update(self):
        """A model the self-calibration measured (an :class:`anc_core.identify.ModelUpdate`)
        that the controllers must be rebuilt on, once; None when there is none."""
        upd, self.model_update = self.model_update, None
        return upd

    def set_enabled(self, on: bool, fade_frames: int = 8):
        """Fade the drives to zero (off) or back to full (on) over ``fade_frames`` frames,
        linearly per sample; the controller holds (no updates) while the gain is below 1.
        Before the session's first drive the gain is set at once (nothing has played)."""
        fade_frames = max(int(fade_frames), 0)
        self.gain_target = 1.0 if on else 0.0
        n = fade_frames * self.s.N
        self.gain_step = 1.0 / n if n else 1.0
        if self.next_drive == 0 and not self.sent:  # nothing has played: at once, no event
            self.gain, self.gain_step = self.gain_target, 1.0
            return
        self.events.append(Fade(self.next_drive, self.gain_target, fade_frames))

    # -- the frame loop -------------------------------------------------------------------
    def step(self, now: float) -> list[tuple[int, np.ndarray]]:
        """Drives that are ready, in frame order: [(b, u_b)]."""
        out = []
        while True:
            if self.expect is not None:
                b = self.expect
                if b in self.errors:
                    self._close(b, self.errors.pop(b))
                elif self.refs and self.wait_since is not None and \
                        now - self.wait_since > self._wait_s():
                    self._skip(b, 'error frame missing' + (' (late)' if self.realtime
                                                          else ''))
                else:
                    if self.refs and self.wait_since is None:
                        self.wait_since = now
                    return out
            if not self.refs or (self.ctrl is None and self.pending is None
                                 and self.selfcal is None):
                return out  # (no controller yet: frames wait in the window)
            if self.realtime:
                self._drop_dead()
            b = min(self.refs)
            if b > self.next_drive:
                if self.wait_since is None:
                    self.wait_since = now
                    return out
                if now - self.wait_since <= self._wait_s():
                    return out
                self.stats['gaps'] += 1
                self.events.append(Gap(self.next_drive, b - self.next_drive))
                self.next_drive = b
            out.append((b, self._drive(b, self.refs.pop(b))))

    def _drop_dead(self):
        """Drop the reference frames whose drive could no longer play (see the module
        docstring): those up to the newest one's index - 1 - io_latency // N."""
        last = max(self.refs) - 1 - self.s.io_latency // self.s.N
        if min(self.refs) > last:
            return
        dead = sorted(k for k in self.refs if k <= last)
        for k in dead:
            del self.refs[k]
            self.errors.pop(k, None)
        self.stats['dropped'] += len(dead)
        self.events.append(Dropped(dead[0], len(dead)))
        self.next_drive = max(self.next_drive, last + 1)

    def _wait_s(self) -> float:
        return 0.3 * self.s.period_s if self.realtime else self.error_wait_s

    def _drive(self, b: int, x: np.ndarray) -> np.ndarray:
        self.wait_since = None
        if self.pending is not None:
            self._apply_pending(b)
        N = x.shape[1]
        self.next_drive = b + 1
        self._remember(x)
        if self.ctrl is None:  # self-calibration before its first model: aux noise only
            self.expect, self.expect_adapts = b, False
            return self._finish_drive(b, x, np.zeros((self.s.K, N)), False)
        u = self.ctrl.drive(x)
        self.expect, self.expect_adapts = b, True
        if self.handover is not None:
            self.handover.drive(b, x)
        reason = ''
        if not np.all(np.isfinite(u)):
            reason = 'controller output is NaN/Inf'
        else:
            with np.errstate(over='ignore'):
                rms = float(np.sqrt(np.mean(u ** 2)))
            if rms > self.output_limit:
                reason = f'drive RMS {rms:.3g} above the output limit {self.output_limit:.3g}'
        if reason:
            self._trip(b, reason, now_frame=True)
        if self.mute_next or self.held:
            u = np.zeros_like(u)
            self.mute_next = False
        g = self._gains(N)
        if g is not None:
            u = u * g
        ctl = self.selfcal is None or self.selfcal.control_on
        if not ctl:  # the self-calibration holds the controller muted (a model is missing)
            u = np.zeros_like(u)
        return self._finish_drive(b, x, u, ctl)

    def _finish_drive(self, b: int, x: np.ndarray, u: np.ndarray, ctl: bool) -> np.ndarray:
        if self.selfcal is not None:
            u = u + self.selfcal.aux(b)
        if self.silent and self.gain == 0.0:  # faded out and silenced: the aux noise too
            u = np.zeros_like(u)
        np.clip(u, -self.output_limit, self.output_limit, out=u)
        self.zero_drive[b] = not np.any(u)
        if self.selfcal is not None:
            self.sent[b] = (x, u, ctl)
        if self.handover is not None:
            self.handover.played(b, u, self.output_limit)
        return u

    def _remember(self, x: np.ndarray):
        """Keep the last ``PRIME_SAMPLES`` of the reference (see ``_apply_pending``)."""
        self.recent.append(x)
        self.recent_n += x.shape[1]
        while self.recent_n - self.recent[0].shape[1] >= PRIME_SAMPLES:
            self.recent_n -= self.recent.popleft().shape[1]

    def _gains(self, N: int) -> np.ndarray | None:
        if self.gain == self.gain_target and self.gain == 1.0:
            return None
        d = math.copysign(self.gain_step, self.gain_target - self.gain)
        g = self.gain + d * np.arange(1, N + 1)
        g = np.minimum(g, self.gain_target) if d > 0 else np.maximum(g, self.gain_target)
        self.gain = float(g[-1])
        return g

    def _close(self, b: int, e: np.ndarray):
        self.expect = None
        self.wait_since = None
        self.errors = {k: v for k, v in self.errors.items() if k > b}
        epow = np.mean(e ** 2, axis=1)
        self.stats['frames'] += 1
        self.epow[b] = epow
        if self.zero_drive.pop(b, False):
            self.zero_frames += 1
            self.zero_level, self.zero_seen = self._level(self.zero_level, self.zero_seen,
                                                          epow, e.shape[1])
        for old in [k for k in self.zero_drive if k < b]:
            del self.zero_drive[old]
        for old in [k for k in self.epow if k < b - 1]:
            self._emit_metric(old, force=True)
        self._emit_metric(b)
        ctl = self._observe(b, e)
        if self.handover is not None:
            if not ctl or self.held:  # muted (a change) or held: the model is in doubt
                self.handover = None
            elif self.handover.close(b, e):
                h, self.handover = self.handover, None
                self.pending = (h.ctrl, h.changed, False, h.model, False, 'ready', h.frames)
        if not self.expect_adapts:
            return
        if not ctl:  # muted by the self-calibration: the controller holds
            self.ctrl.skip_adapt()
            return
        reason = self._guard(epow)
        if reason:
            self.ctrl.skip_adapt()
            self._trip(b, reason)
            return
        if self.gain < 1.0 or self.held:
            self.ctrl.skip_adapt()  # hold while faded or muted
            return
        self.ctrl.adapt(e)
        self.stats['adapted'] += 1

    def _observe(self, b: int, e: np.ndarray | None) -> bool:
        """Hand the closed frame to the self-calibration; whether control drove it."""
        if self.selfcal is None:
            return True
        x, u, ctl = self.sent.pop(b, (None, None, True))
        for old in [k for k in self.sent if k < b]:
            del self.sent[old]
        if x is not None:
            self.selfcal.observe(b, x, u, e)
            self.events.extend(self.selfcal.drain())
            upd = self.selfcal.take_update()
            if upd is not None:
                self.model_update = upd
        return ctl

    def _skip(self, b: int, why: str):
        self._observe(b, None)
        if self.handover is not None:
            self.handover.skip(b)
        self.expect = None
        self.wait_since = None
        if self.expect_adapts:
            self.ctrl.skip_adapt()
        self.stats['skipped_updates'] += 1
        if self.realtime:
            self.stats['late_frames'] += 1
        self.events.append(Skipped(b, why))

    def _level(self, old, seen: int, p: np.ndarray, n: int):
        """A pre-control level after a frame of ``n`` samples of power ``p``: the mean of all
        seen up to LEVEL_S, then an exponential average over LEVEL_S. Returns (level,
        samples seen)."""
        if old is None:
            return p, n
        w = n / min(seen + n, max(LEVEL_S * self.s.fs, n))
        return old + w * (p - old), seen + n

    def level(self) -> np.ndarray | None:
        """The pre-control level: the disturbance power, else that of silent-drive frames."""
        if self.d_level is not None:
            return self.d_level
        return self.zero_level if self.zero_frames >= 1 else None

    def _level_seen_s(self) -> float:
        return (self.d_seen if self.d_level is not None else self.zero_seen) / self.s.fs

    def _guard(self, epow: np.ndarray) -> str:
        ref = self.level()
        if ref is None or self._level_seen_s() < LEVEL_MIN_S:
            return ''
        ref = np.maximum(ref, 1e-30)
        ratio = epow / ref
        if np.any(ratio > 10 ** (self.guard.guard_db / 10)):
            return (f'error power {10 * np.log10(ratio.max()):.1f} dB above the pre-control '
                    f'level')
        a = min(1.0, self.s.N / (0.25 * self.s.fs))
        self.smooth = epow if self.smooth is None else (1 - a) * self.smooth + a * epow
        trusted = self.d_level is not None or self.zero_frames >= 4
        if trusted and np.any(self.smooth > ref * 10 ** (self.guard.louder_db / 10)):
            self.louder_frames += 1
            if self.louder_frames * self.s.period_s >= self.guard.louder_s:
                return (f'louder than no control for {self.guard.louder_s:g} s '
                        f'(smoothed error {10 * np.log10((self.smooth / ref).max()):.1f} dB '
                        f'above the pre-control level)')
        else:
            self.louder_frames = 0
        return ''

    def _trip(self, b: int, reason: str, now_frame: bool = False):
        """Mute the next drive and reset; back off or hold on repeated trips."""
        self.stats['guard_trips'] += 1
        t = b * self.s.period_s
        repeated = self.last_trip_t is not None and \
            t - self.last_trip_t <= self.guard.backoff_window_s
        self.last_trip_t = t
        self.smooth = None
        self.louder_frames = 0
        action = 'muted and reset'
        if repeated and self.backoffs >= self.guard.max_backoffs:
            self.held = True
            action = 'held muted (too many trips)'
            self.events.append(Hold(b, f'{self.stats["guard_trips"]} guard trips; the last: '
                                       f'{reason}'))
        elif repeated and self.build is not None and self.ctrl.mu > 0:
            mu = self.ctrl.mu / 2
            self.events.append(BackOff(b, self.ctrl.mu, mu))
            # The same controller at half the step, of the same kind (normalized or not).
            self.ctrl = self.build(self.ctrl.name, dataclasses.replace(
                self.ctrl.cfg, mu=mu, normalized=self.ctrl.normalized))
            self.backoffs += 1
            self.stats['back_offs'] += 1
            action = f'muted, step halved to {mu:g}'
        self.events.append(GuardTrip(b, reason, action))
        if now_frame:
            # The drive of this frame is computed already: close its frame (no update
            # when its error comes) and start over; this very drive becomes silence.
            self.ctrl.skip_adapt()
            self.expect_adapts = False
        self.ctrl.reset()
        self.mute_next = True

    def _apply_pending(self, b: int):
        ctrl, changed, warm, model, resume, handover, *done = self.pending
        self.pending = None
        old = self.ctrl
        if handover == 'ready':  # it adapted beside the driver: it takes over as it is
            self._install(b, ctrl, old, changed, model, False, False, True,
                          done[0] * self.s.N / self.s.fs)
            return
        # a decoupled controller replacing a linear one that adapts and drives, on a
        # measured model (the fallback that drove while DecNet trained) or when asked
        linear = old is not None and old.adaptive and not hasattr(old, 'adopt_drive')
        if (handover or model is not None) and not warm and linear and not self.held \
                and hasattr(ctrl, 'adopt_drive'):
            self._prepare_cold(ctrl, old, False)
            S = (model.secondary if model is not None else ctrl.ctx.paths.secondary)
            self.handover = _HandOver(ctrl, S, changed, model, self.s, self.output_limit)
            return
        mapped = False
        if warm and old is not None and type(old) is type(ctrl):
            ctrl.load_state(old.state())
        else:
            warm = False
            mapped = self._prepare_cold(ctrl, old, resume)
            parked = self.parked.get(ctrl.name) if resume and not mapped else None
            resume = parked is not None and parked[1] == getattr(ctrl, 'tau', None) and \
                ctrl.load_weights(parked[0])
        self._install(b, ctrl, old, changed, model, warm, bool(resume), mapped, 0.0)

    def _prepare_cold(self, ctrl: Controller, old: Controller | None, resume: bool) -> bool:
        """A cold controller mid-session: a decoupled one taking over from a linear one
        (the fallback that drove while DecNet trained) starts from the weights that play
        its drive (those are adapted to the plant as it is now, so they win over weights
        to resume); it starts with the reference history the session has (its regressors
        and step normalization full, not empty: an empty history under a full error makes
        the first normalized steps huge). True if the weights were mapped."""
        mapped = old is not None and hasattr(ctrl, 'adopt_drive') and ctrl.adopt_drive(old)
        if self.recent:
            ctrl.drive(np.concatenate(list(self.recent), axis=1))
            ctrl.skip_adapt()
        return bool(mapped)

    def _install(self, b, ctrl, old, changed, model, warm, resumed, mapped, beside_s):
        if old is not None and hasattr(old, 'load_weights'):
            # the weights of the kind swapped out, for a later ``resume``
            self.parked[old.name] = (old.state(), getattr(old, 'tau', None))
        if model is not None and self.selfcal is not None:
            self.selfcal.adopted(model)
        self.ctrl = ctrl
        self.held = False
        self.backoffs = 0
        self.last_trip_t = None
        self.stats['swaps'] += 1
        self.events.append(Swap(b, old.name if old is not None else '-', ctrl.name, ctrl.mu,
                                warm, ','.join(sorted(changed)), resumed, mapped,
                                round(beside_s, 3)))

    def _emit_metric(self, b: int, force: bool = False):
        if b not in self.epow:
            return
        if b not in self.dpow and not force and self.s.publish_disturbance:
            return
        epow = self.epow.pop(b)
        dp = self.dpow.pop(b, None)
        nr = None if dp is None else 10 * np.log10(np.maximum(dp, 1e-30) /
                                                   np.maximum(epow, 1e-30))
        self.metrics.append(Metric(b, 10 * np.log10(np.maximum(epow, 1e-30)), nr))

    def drain(self) -> tuple[list[Event], list[Metric]]:
        ev, me = self.events, self.metrics
        self.events, self.metrics = [], []
        return ev, me


class DriveGate:
    """The simulator's acceptance of drive frames. A drive's frame_id token is
    ``SESSION/CONTROLLER``: it must carry the session's source token (which the controller
    read from /anc/config, so stray publishers and replays of other sessions are refused),
    and the first controller seen is locked (a second controller is refused). The frame
    must be within ``window`` frames of the frame in flight, finite and below ``max_abs`` in
    magnitude. ``offer`` returns the reason of a rejection or ''."""

    def __init__(self, max_abs: float, session_source: str = '', window: int = 64):
        self.max_abs = float(max_abs)
        self.session_source = session_source
        self.window = int(window)
        self.controller: str | None = None
        self.rejected = 0

    def offer(self, b: int, u: np.ndarray, token: str, current: int) -> str:
        src, _, ctl = token.partition('/')
        reason = ''
        if self.session_source and src != self.session_source:
            reason = f'not from this session (token {token!r})'
        elif self.controller is not None and ctl != self.controller:
            reason = (f'from another controller ({ctl!r}; the session has '
                      f'{self.controller!r})')
        elif not current - self.window <= b < current + self.window:
            reason = f'drive for frame {b} while frame {current} is in flight'
        elif not np.all(np.isfinite(u)):
            reason = 'drive contains NaN or Inf'
        elif float(np.max(np.abs(u))) > self.max_abs:
            reason = (f'drive magnitude {float(np.max(np.abs(u))):.3g} above the accepted '
                      f'{self.max_abs:.3g}')
        if reason:
            self.rejected += 1
        elif self.controller is None:
            self.controller = ctl
        return reason


class _HandOver:
    """A controller adapting beside the one that drives (see ``request_swap``): it sees
    the reference, computes its drive (not played), and adapts on the error it would have
    given, e_v = e - S_hat * u_played + S_hat * u_own, S_hat the model it is built on."""

    def __init__(self, ctrl: Controller, S: np.ndarray, changed: set, model, session,
                 output_limit: float):
        from .plant import StreamingFIR

        self.ctrl, self.changed, self.model = ctrl, set(changed), model
        self.played_fir, self.own_fir = StreamingFIR(S), StreamingFIR(S)
        self.own: dict[int, np.ndarray] = {}
        self.delta: dict[int, np.ndarray] = {}
        self.p_virtual = self.p_real = None
        self.frames = 0
        self.min_frames = max(int(math.ceil(HANDOVER_MIN_S * session.fs / session.N)), 1)
        self.max_frames = max(int(math.ceil(HANDOVER_MAX_S * session.fs / session.N)), 1)
        self.then: float | None = None  # p_virtual min_frames ago

    def drive(self, b: int, x: np.ndarray):
        u = self.ctrl.drive(x)
        self.own[b] = u if np.all(np.isfinite(u)) else np.zeros_like(u)

    def played(self, b: int, u: np.ndarray, limit: float):
        own = self.own.pop(b, None)
        if own is None:
            return
        own = np.clip(own, -limit, limit)
        self.delta[b] = self.own_fir(own) - self.played_fir(u)

    def skip(self, b: int):
        if self.delta.pop(b, None) is not None:
            self.ctrl.skip_adapt()

    def close(self, b: int, e: np.ndarray) -> bool:
        """Adapt on frame b's virtual error; True once it may take over."""
        delta = self.delta.pop(b, None)
        if delta is None:
            return False
        ev = e + delta
        self.ctrl.adapt(ev)
        self.frames += 1
        pv, pr = float(np.mean(ev ** 2)), float(np.mean(e ** 2))
        a = 0.1
        self.p_virtual = pv if self.p_virtual is None else (1 - a) * self.p_virtual + a * pv
        self.p_real = pr if self.p_real is None else (1 - a) * self.p_real + a * pr
        if self.frames >= self.max_frames:
            return True
        if self.frames % self.min_frames:
            return False
        good = self.p_virtual <= self.p_real * 10 ** (HANDOVER_MARGIN_DB / 10)
        flat = self.then is not None and \
            self.p_virtual > self.then * 10 ** (-HANDOVER_PLATEAU_DB / 10)
        self.then = self.p_virtual
        return good or flat
