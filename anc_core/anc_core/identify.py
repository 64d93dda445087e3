"""Secondary-path identification: the controller measures its own plant.

The controller knows what a real stack knows: the reference x it reads, the drives u it
sent, and the error e it hears. It models the microphones jointly as

    e_k(n) = sum_l s_kl * u_l(n) + sum_r p_kr * x_r(n) + eta_k(n)

and estimates S (K, K, Ls) and P (K, R, Lp) together by exponentially weighted least
squares (:class:`anc_core.estimator.JointLS`). The regressor is the drive actually sent
(control plus the auxiliary noise v, clipped as played), so the model holds whatever the
controller does; the auxiliary noise, uncorrelated per speaker and with x, is what makes S
identifiable while the control part of u is a filtered x. Modelling the disturbance
through x is what frees the estimate from the primary noise: what is left is eta and the
unmodelled parts, so the auxiliary noise can be 20 dB or more below the disturbance and S
still comes out within -30 dB on the built-in sets in a few seconds (``anc identify``,
tests).

:class:`SelfCal` is the schedule the controller runtime runs (the same code offline and in
the graph):

  quiet     the first ``QUIET_S`` of the session: silence, the error level is measured;
  start-up  ``seconds`` of auxiliary noise alone, its level ``aux_db`` below the measured
            error level at the loudest microphone (re-aimed at every solve from the model
            so far; the first probe is 40 dB lower still, so no set is ever blasted);
            then the model is handed over (:class:`ModelUpdate`) and control starts;
  track     control runs; the auxiliary noise goes on ``track_db`` below the current error
            level (its residual is part of the error the session reports); the model's
            prediction residual is watched frame by frame: a rise of ``detect_db`` over
            its running level, held for ``DETECT_HOLD_S``, is a change (``ChangeDetected``):
            the controller is muted at once (the cabin is never left with a controller on
            a wrong model);
  re-identify  ``max(seconds / 2, 1 s)`` of auxiliary noise at ``aux_db`` with a fresh
            estimate; a model that differs from the controller's by more than
            ``rebuild_db`` (misalignment) is handed over (the controllers are rebuilt on
            it); otherwise control resumes on the model it had;
  refine    after a change, once the estimate has run ``seconds`` in all (re-identification
            and tracking, or less when it predicts ``target_db``), the tracked model is
            handed over again (``reason`` 'refine'): a controller that must train
            (DecNet) trains on it, not on the shorter re-identification, while the
            fallback drives (see :func:`anc_core.host.rebuild_plan`).

A slow drift (the tracked model leaving the controller's by ``rebuild_db`` with no jump
of the residual, while the estimate's own predicted misalignment is ``DRIFT_MARGIN_DB``
below that) is handed over too, without muting (``reason`` 'drift').

Every ``solve_s`` the model is solved on a worker thread (:meth:`JointLS.solve_later`),
off the frame path: gathering the normal equations, the Cholesky solve and the inverse of
its covariance take 0.5-2 ms at K = 2 and 2-8 ms at K = 8 on two busy cores, more than a
small frame can spare. While tracking a model that holds, the solves come every
``forget_s / TRACK_SOLVES_PER_MEMORY`` instead (a change is caught frame by frame by the
residual, not by a solve), and only those that decide something carry the taps' variance.
A solve's result is acted on when the frame ``SOLVE_LAG_S`` later closes (waiting for it
only if it is later still), so every decision falls on the same frame offline and in the
graph, however fast the thread ran.

Every model handed over comes with an :class:`anc_core.session.Identified` event (its fit,
SNR, delays and, when the truth is known for metrics, its misalignment per path).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from . import fields
from .estimator import (  # noqa: F401  (the estimator's names, re-exported)
    JointLS,
    Solution,
    lagged,
    one_blas_thread,
)
from .paths import PathSet
from .session import ChangeDetected, Event, Identified, IdentifyFailed

# The drive clip before any model exists (the aux noise is all that plays, and its level is
# bounded by the schedule); the controller's clip follows from the first model.
PROVISIONAL_LIMIT = 1e30
QUIET_S = 0.25  # silence at the start of a session: the error level without any drive
PROBE_DB = -40.0  # the first auxiliary level, below the target, before any model exists
MIN_BLOCK = 64  # samples: the estimator's smallest update
MIN_IDENTIFY_S = 1.0  # the shortest identification (the auxiliary level is still rising before)
DETECT_FAST_S = 0.03  # the change detector's short residual average
DETECT_SLOW_S = 2.0  # its running level
DETECT_ARM_S = 0.5  # after a model is adopted, the detector learns its level this long
DETECT_HOLD_S = 0.1  # the residual must stay high this long (a frame played as silence
#                      in a realtime deadline miss is no change of the paths)
DRIFT_MARGIN_DB = 6.0  # a drift counts when the estimate's own misalignment is this far
#                        below rebuild_db
MAX_STEP_DB = 20.0  # the auxiliary level rises by at most this much per solve
TRACK_SOLVES_PER_MEMORY = 5  # solves per forget_s while tracking a model that holds
SOLVE_LAG_S = 0.1  # a solve's result is acted on this long after it was asked for (it
#                    runs off the frame path)


class IdentifyError(ValueError):
    """A bad identification setting, or a model that does not fit the session."""


@dataclasses.dataclass(frozen=True)
class IdentifyConfig:
    """Settings of the identification (ROS parameters ``identify_seconds``, ``aux_db``).

    ``taps`` (S_hat) and ``primary_taps`` (P_hat): 0 = 32 ms and 64 ms at fs (64 and 128
    taps at 2 kHz: the built-in secondary paths with 16 ms of device latency to spare).
    """

    seconds: float = 10.0  # start-up identification, at most, s
    target_db: float = -40.0  # ... or until every path's predicted misalignment is below
    aux_db: float = -20.0  # start-up and re-identification: aux at the mics vs the error
    track_db: float = -15.0  # while control runs: aux at the mics vs the current error
    taps: int = 0
    primary_taps: int = 0
    forget_s: float = 5.0  # memory of the tracking estimate
    solve_s: float = 0.25  # how often the model is solved and the residual checked
    detect_db: float = 10.0  # residual rise that flags a change
    rebuild_db: float = -15.0  # misalignment vs the controller's model that rebuilds it
    online: bool = True  # track and re-identify while control runs
    seed: int = 0

    def __post_init__(self):
        checks = {'seconds': (0.5, 600.0), 'target_db': (-80.0, 0.0),
                  'aux_db': (-60.0, 0.0), 'track_db': (-60.0, 0.0),
                  'forget_s': (0.5, 3600.0), 'solve_s': (0.01, 10.0),
                  'detect_db': (1.0, 60.0), 'rebuild_db': (-60.0, 0.0)}
        for name, (lo, hi) in checks.items():
            fields.within(self, name, lo, hi, say='a number in', error=IdentifyError)
        for name in ('taps', 'primary_taps'):
            fields.int_within(self, name, 0, 8192, ' (0 = from fs)', error=IdentifyError)

    def secondary_taps(self, fs: int) -> int:
        return int(self.taps) or max(int(round(0.032 * fs)), 8)

    def primary_length(self, fs: int) -> int:
        return int(self.primary_taps) or max(int(round(0.064 * fs)), 16)


# -- measures -------------------------------------------------------------------------------

def _pad_to(a: np.ndarray, L: int) -> np.ndarray:
    return np.concatenate([a, np.zeros(a.shape[:-1] + (L - a.shape[-1],))], axis=-1) \
        if a.shape[-1] < L else a


def misalignment_db(S_hat: np.ndarray, S: np.ndarray) -> np.ndarray:
    """Per path: 10 log10(|s_hat - s|^2 / |s|^2), both zero-padded to one length (K, K)."""
    L = max(S_hat.shape[-1], S.shape[-1])
    a, b = _pad_to(np.asarray(S_hat, float), L), _pad_to(np.asarray(S, float), L)
    num = np.sum((a - b) ** 2, axis=-1)
    den = np.maximum(np.sum(b ** 2, axis=-1), 1e-30)
    return 10 * np.log10(np.maximum(num / den, 1e-30))


def relative_change_db(S_new: np.ndarray, S_old: np.ndarray) -> float:
    """How far a model moved: 10 log10(|S_new - S_old|^2 / |S_old|^2) over all paths."""
    L = max(S_new.shape[-1], S_old.shape[-1])
    a, b = _pad_to(np.asarray(S_new, float), L), _pad_to(np.asarray(S_old, float), L)
    return float(10 * np.log10(max(np.sum((a - b) ** 2) / max(np.sum(b ** 2), 1e-30),
                                   1e-30)))


def model_pathset(S: np.ndarray, P: np.ndarray, fs: int, meta: dict) -> PathSet:
    """The identified model as a path set (what every controller builds from)."""
    return PathSet(P, S, fs, dict({'name': 'identified', 'source': 'identified'}, **meta))


# -- the schedule -------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class ModelUpdate:
    """A model for the controllers: build them on ``paths``. ``reason``: 'start-up',
    'change' (the controller is muted until a controller on it is swapped in), 'refine'
    (the same paths, measured longer after a change) or 'drift'. ``refined``: a 'refine'
    update of this model follows (a controller that must train waits for it)."""

    frame: int
    paths: PathSet
    reason: str
    change_db: float  # vs the model the controller had (nan at start-up)
    refined: bool = False


class SelfCal:
    """The identification schedule of one session (see the module docstring).

    The runtime calls ``aux(b)`` for the noise to add to drive b, ``observe(b, x, u, e)``
    when frame b closes (``e`` None: its error frame was lost), reads ``control_on``, takes
    ``take_update()`` and calls ``adopted(paths)`` once a controller on a model drives.
    ``truth(frame) -> S`` (optional) is for metrics only: the misalignment in the events.
    ``start`` (a PathSet) skips the start-up identification: control starts at once on it
    and online tracking checks it.
    """

    def __init__(self, cfg: IdentifyConfig, fs: int, K: int, R: int, N: int,
                 truth: Callable[[int], np.ndarray] | None = None,
                 start: PathSet | None = None):
        self.cfg, self.fs, self.K, self.R, self.N = cfg, int(fs), int(K), int(R), int(N)
        self.truth = truth
        self.Ls, self.Lp = cfg.secondary_taps(fs), cfg.primary_length(fs)
        lam = math.exp(-1.0 / (cfg.forget_s * fs))
        self.est = JointLS(K, R, self.Ls, self.Lp, forget=1.0)  # start-up: no forgetting
        self.lam = lam
        self.rng = np.random.default_rng(cfg.seed + 7919)
        self.sigma = 0.0  # RMS of the auxiliary noise per speaker
        self.events: list[Event] = []
        self.update: ModelUpdate | None = None
        self.model: PathSet | None = None  # the model the controller runs on
        self.S_m = self.P_m = None
        self.quiet_frames = max(int(round(QUIET_S * fs / N)), 1)
        self.quiet_until = self.quiet_frames  # the frame the quiet phase ends at
        self.solve_samples = max(int(round(cfg.solve_s * fs)), 1)
        # while tracking a model that holds, solves are sparser (the estimate's memory is
        # forget_s; a change is caught frame by frame by the residual, not by a solve)
        self.track_samples = max(self.solve_samples, int(round(
            cfg.forget_s * fs / TRACK_SOLVES_PER_MEMORY)))
        self.gather: list = []  # frames waiting to make a block of MIN_BLOCK samples
        self.gathered = 0
        self.level = None  # (K,) error power without any drive
        self.e_level = None  # (K,) smoothed error power (the track phase)
        self.res_level = self.res_fast = None  # the change detector (track phase)
        self.track_n = 0
        self.high_n = 0
        self.phase_start = 0
        self.since_solve = 0
        self.block: list = []
        self.drift_solves = 0
        self.drift_var = False  # the next tracking solve brings its taps' variance
        self.refining = False  # after a change: the tracked model is handed over again
        # the solve in flight: (future, the frame its result is due, phase, epow); a solve
        # of another phase than the one it is due in is dropped (a change resets the
        # estimate only in leaving the track phase)
        self.pending: tuple | None = None
        self.solve_lag = max(int(round(SOLVE_LAG_S * fs / N)), 1)  # frames
        if start is not None:
            if (start.K, start.R, start.fs) != (self.K, self.R, self.fs):
                raise IdentifyError(f'model {start.name!r} has K {start.K}, R {start.R}, '
                                    f'fs {start.fs}; the session K {K}, R {R}, fs {fs}')
            self.phase = 'track'
            self._adopt_arrays(start)
            self.model = start
            self.est.forget = lam
        else:
            self.phase = 'quiet'

    # -- what the runtime asks ----------------------------------------------------------
    @property
    def control_on(self) -> bool:
        """Whether the controller may drive (and adapt) now."""
        return self.phase == 'track'

    def aux(self, b: int) -> np.ndarray:
        """The auxiliary noise of drive b (K, N): zero in the quiet phase."""
        if self.phase == 'quiet' or self.sigma <= 0 or \
                (self.phase == 'track' and not self.cfg.online):
            return np.zeros((self.K, self.N))
        return self.sigma * self.rng.standard_normal((self.K, self.N))

    def take_update(self) -> ModelUpdate | None:
        upd, self.update = self.update, None
        return upd

    def adopted(self, ps: PathSet):
        """A controller built on ``ps`` drives now: track against it."""
        self.model = ps
        self._adopt_arrays(ps)
        if self.phase == 'awaiting':
            self._to_track()

    def drain(self) -> list[Event]:
        ev, self.events = self.events, []
        return ev

    # -- frames ---------------------------------------------------------------------------
    def observe(self, b: int, x: np.ndarray, u: np.ndarray, e: np.ndarray | None):
        """Frame b closed: its reference, the drive sent and its error (None: lost).
        Frames shorter than ``MIN_BLOCK`` are gathered into blocks of at least that many
        samples first (the estimate is the same; the cost per sample is not)."""
        if e is None:
            self._flush()
            self._block(b, x, u, None)
        else:
            self.gather.append((x, u, e))
            self.gathered += x.shape[1]
            if self.gathered >= MIN_BLOCK:
                xs, us, es = (np.concatenate([f[i] for f in self.gather], axis=1)
                              for i in range(3))
                self.gather, self.gathered = [], 0
                self._block(b, xs, us, es)
        if self.pending is not None and b >= self.pending[1]:
            self._collect(b)

    def _flush(self):
        if self.gather:
            xs, us, es = (np.concatenate([f[i] for f in self.gather], axis=1)
                          for i in range(3))
            self.gather, self.gathered = [], 0
            self.est.update(xs, us, es)  # (a lost frame follows: no phase step here)

    def _block(self, b: int, x: np.ndarray, u: np.ndarray, e: np.ndarray | None):
        """A block that ends with frame b."""
        self.est.update(x, u, e)
        n = x.shape[1]
        if e is not None:
            epow = np.mean(e ** 2, axis=1)
            self.block.append(epow)
            if self.phase == 'track' and self.S_m is not None and self.cfg.online:
                r = e - self.est.prediction(self.theta_m)
                if self._detect(b, np.mean(r ** 2, axis=1), n):
                    return
        self.since_solve += n
        if self.phase == 'quiet':
            if b + 1 >= self.quiet_until and self.block and not np.any(self.block):
                # silent microphones: no level to aim at, and no data that fits the plant
                # heard later: wait for one, from a fresh estimate
                self.block = []
                self.est.reset()
            elif b + 1 >= self.quiet_until and self.block:
                self.level = np.mean(self.block, axis=0)
                self.block = []
                self.sigma = self._sigma_for(None, self.level, self.cfg.aux_db + PROBE_DB)
                self._enter('start-up', b)
            return
        if self.since_solve >= self._solve_every():
            self.since_solve = 0
            self._submit(b)

    def _solve_every(self) -> int:
        """Samples between solves: ``solve_s``, or while tracking a model that holds (the
        aux noise aimed once, no refinement, no drift in view) ``forget_s /
        TRACK_SOLVES_PER_MEMORY``."""
        quiet = self.phase == 'track' and not self.refining and not self.drift_var and \
            self.e_level is not None
        return self.track_samples if quiet else self.solve_samples

    def _enter(self, phase: str, b: int | None):
        self.phase = phase
        self.phase_start = b + 1 if b is not None else self.phase_start
        self.since_solve = 0
        self.block = []

    def _elapsed_s(self, b: int) -> float:
        return (b + 1 - self.phase_start) * self.N / self.fs

    def _sigma_for(self, S: np.ndarray | None, level: np.ndarray, db: float) -> float:
        """The per-speaker RMS that puts the aux noise ``db`` below ``level`` at the
        loudest mic (with S None: as if every path had unit gain)."""
        gain = np.full(self.K, float(self.K)) if S is None else \
            np.sum(S ** 2, axis=(1, 2))  # (K,) aux power at mic k per unit variance
        target = 10 ** (db / 10) * np.asarray(level, float)
        s2 = float(np.min(target / np.maximum(gain, 1e-30)))
        s = math.sqrt(max(s2, 0.0))
        if self.sigma > 0:  # at most MAX_STEP_DB up per solve
            s = min(s, self.sigma * 10 ** (MAX_STEP_DB / 20))
        return s

    def _submit(self, b: int):
        """Time to solve: the solve runs on the solve thread, and its result is acted on
        when frame ``b + solve_lag`` closes, whatever the thread's speed (so a session
        offline and one in the graph take the same decisions at the same frames)."""
        epow = np.mean(self.block, axis=0) if self.block else None
        self.block = []
        if not self._solves():
            return
        if self.pending is not None:  # the last one is not yet due (solve_s < the lag)
            self._collect(b)
            if not self._solves():
                return
        # the taps' variance (a triangular inverse, half a solve's cost) only where it is
        # used: the identification's stop, the refinement, and a drift check
        var = self.phase != 'track' or self.refining or self.drift_var
        self.pending = (self.est.solve_later(with_var=var), b + self.solve_lag, self.phase,
                        epow)

    def _solves(self) -> bool:
        """Whether the phase uses a solve (start-up and re-identification; tracking when
        online)."""
        return self.phase in ('start-up', 're-identify') or \
            (self.phase == 'track' and self.cfg.online)

    def _collect(self, b: int):
        """Act on the solve in flight (waiting for it, if it is late)."""
        fut, _, phase, epow = self.pending
        self.pending = None
        sol = fut.result()
        if phase == self.phase:  # else: the phase ended (a model, or a change)
            self._tick(b, sol, epow)

    def _tick(self, b: int, sol: Solution, epow: np.ndarray | None):
        S, res = sol.S, sol.res
        if self.phase in ('start-up', 're-identify'):
            ref = self.level if self.phase == 'start-up' or epow is None else epow
            self.sigma = self._sigma_for(S, ref, self.cfg.aux_db)
            need = self.cfg.seconds if self.phase == 'start-up' else \
                max(self.cfg.seconds / 2, 1.0)
            elapsed = self._elapsed_s(b)
            if elapsed >= need or (elapsed >= MIN_IDENTIFY_S and self._good_enough(sol)):
                self._identified(b, sol)
            return
        # track: aim the aux noise, watch the residual, compare the tracked model
        if epow is not None:
            self.e_level = epow if self.e_level is None else 0.5 * self.e_level + 0.5 * epow
        if self.e_level is not None:
            self.sigma = self._sigma_for(S if self.est.weight > self.fs else self.S_m,
                                         self.e_level, self.cfg.track_db)
        if self.refining and (self._elapsed_s(b) >= self.cfg.seconds or
                              self._good_enough(sol)):
            self.refining = False
            self._hand_over(b, sol, 'refine', relative_change_db(S, self.S_m))
            return
        # a slow drift: the tracked model leaves the controller's (with enough data, and
        # by more than its own uncertainty: a noisy estimate is no drift)
        if self.est.weight >= self.cfg.forget_s * self.fs * 0.5 and self.S_m is not None:
            dist = relative_change_db(S, self.S_m)
            self.drift_var = dist > self.cfg.rebuild_db
            if self.drift_var and sol.var is None:
                return  # (judged on the next solve, with the estimate's own uncertainty)
            sure = self.drift_var and float(np.max(
                self.est.fit_db(S, res, var=sol.var))) < self.cfg.rebuild_db - DRIFT_MARGIN_DB
            self.drift_solves = self.drift_solves + 1 if sure else 0
            if self.drift_solves >= max(int(1.0 / self.cfg.solve_s), 2):
                self.drift_solves = 0
                self._hand_over(b, sol, 'drift', dist)

    def _good_enough(self, sol: Solution) -> bool:
        """Every path's predicted misalignment (on the taps the model keeps) is below
        ``target_db``: the identification can stop before its ``seconds``."""
        if sol.var is None:
            return False
        n = self.est.support(sol.S, sol.res, var=sol.var)
        return float(np.max(self.est.fit_db(sol.S[..., :n], sol.res, n, sol.var))) <= \
            self.cfg.target_db

    def _detect(self, b: int, rp: np.ndarray, n: int) -> bool:
        """The change detector, per frame: the model's prediction residual, smoothed over
        ``DETECT_FAST_S``, against its running level (``DETECT_SLOW_S``; held while the
        fast one is high). A rise of ``detect_db`` at any mic is a change: mute, and
        re-identify with a fresh estimate."""
        af = min(1.0, n / (DETECT_FAST_S * self.fs))
        self.res_fast = rp if self.res_fast is None else (1 - af) * self.res_fast + af * rp
        self.track_n += n
        if self.track_n < DETECT_ARM_S * self.fs:  # arming: the level of this model
            self.res_level = self.res_fast if self.res_level is None else \
                np.maximum(self.res_level, self.res_fast)
            return False
        high = self.res_fast > self.res_level * 10 ** (self.cfg.detect_db / 10)
        if not np.any(high):
            a = min(1.0, n / (DETECT_SLOW_S * self.fs))
            self.res_level = (1 - a) * self.res_level + a * self.res_fast
            self.high_n = 0
            return False
        self.high_n += n
        if self.high_n < DETECT_HOLD_S * self.fs:  # a glitch (a lost or late frame) passes
            return False
        self.high_n = 0
        rise = float(10 * np.log10(np.max(self.res_fast / np.maximum(self.res_level,
                                                                     1e-30))))
        self.events.append(ChangeDetected(b, round(rise, 1), 'muted; re-identifying'))
        self.est.forget = 1.0
        self.est.reset()
        self.refining = False
        ref = self.level if self.level is not None else self.e_level
        self._enter('re-identify', b)
        self.sigma = self._sigma_for(self.S_m, ref, self.cfg.aux_db)
        return True

    def _no_path(self, b: int, sol: Solution) -> bool:
        """Whether the estimate has no direct path s_kk at all (nothing the loudspeakers
        played reached the microphones: the aux noise was silent): then nothing is handed
        over, and the identification starts again from the quiet phase (an IdentifyFailed
        event each time)."""
        n = self.est.support(sol.S, sol.res, var=sol.var)
        if np.any(sol.S[np.arange(self.K), np.arange(self.K), :n]):
            return False
        self.events.append(IdentifyFailed(
            b, 'no secondary path: the loudspeakers reach no microphone (silent or '
               'disconnected)', 'silent; identifying again'))
        self.est.reset()
        self.block, self.level, self.sigma = [], None, 0.0
        self._enter('quiet', b)
        self.quiet_until = b + self.quiet_frames
        return True

    def _identified(self, b: int, sol: Solution):
        S, P = sol.S, sol.P
        if self._no_path(b, sol):
            return
        reason = 'start-up' if self.phase == 'start-up' else 'change'
        dist = float('nan') if self.S_m is None else relative_change_db(S, self.S_m)
        if reason == 'change' and dist <= self.cfg.rebuild_db:
            # the secondary paths did not move (a primary change or a noise burst): the
            # controller resumes on its model, whose primary part is refreshed
            self._event(b, sol, 'change: secondary paths unchanged', dist, False)
            self.P_m = P
            self._to_track()
            return
        # after a change the estimate goes on while the controller drives: it is handed
        # over again, refined, once it has run ``seconds`` in all (unless it is good
        # enough now, or nothing tracks)
        self.refining = reason == 'change' and self.cfg.online and \
            self._elapsed_s(b) < self.cfg.seconds and not self._good_enough(sol)
        self._hand_over(b, sol, reason, dist)
        self.phase = 'awaiting'  # muted until a controller on it drives

    def _to_track(self):
        self._enter('track', None)
        self.est.forget = self.lam
        self._disarm()

    def _disarm(self):
        self.res_level = self.res_fast = None
        self.track_n = self.high_n = 0

    def _hand_over(self, b, sol: Solution, reason, dist):
        if self._no_path(b, sol):
            return
        S, P, res = sol.S, sol.P, sol.res
        seconds = self._elapsed_s(b) if reason != 'drift' else self.cfg.forget_s
        meta = {'identified_at_s': round((b + 1) * self.N / self.fs, 3),
                'reason': reason, 'seconds': round(seconds, 3), 'aux_db': self.cfg.aux_db,
                'model_snr_db': self._snr(S, res)}
        n = self.est.support(S, res, var=sol.var)
        ps = model_pathset(S[..., :n], P, self.fs, dict(meta, taps=n))
        self._event(b, sol, reason, dist, True, n)
        self.update = ModelUpdate(b, ps, reason, dist, refined=self.refining)
        if reason in ('drift', 'refine'):
            self.S_m, self.P_m = S, P  # tracked against from now on
            self._disarm()

    def _snr(self, S, res) -> float:
        aux = self.sigma ** 2 * np.sum(S ** 2, axis=(1, 2))
        return round(float(10 * np.log10(max(np.min(aux / np.maximum(res, 1e-30)),
                                             1e-30))), 1)

    def _event(self, b, sol: Solution, reason, dist, rebuild, taps=None):
        S, P, res, var = sol
        taps = taps or self.Ls
        S = S[..., :taps]  # what is handed over
        mis = ''
        if self.truth is not None:
            m = misalignment_db(S, self.truth(b))
            mis = ','.join(f'{v:.1f}' for v in m.ravel())
        ps = PathSet(P, S, self.fs)
        dl = ps.direct_delays()
        fit = ','.join(f'{v:.1f}' for v in self.est.fit_db(S, res, taps, var).ravel())
        self.events.append(Identified(
            b, reason, round(self._elapsed_s(b) if reason != 'drift' else
                             self.cfg.forget_s, 3), taps, self._snr(S, res),
            int(dl['secondary'].min()), int(dl['primary'].min()), fit, mis,
            round(dist, 1) if math.isfinite(dist) else float('nan'), bool(rebuild)))

    def _adopt_arrays(self, ps: PathSet):
        """The model's arrays at the estimate's lengths (zero-padded, or truncated: a model
        file longer than the estimate is predicted with its first taps)."""
        self.S_m = _pad_to(np.asarray(ps.secondary, float), self.Ls)[..., :self.Ls]
        self.P_m = _pad_to(np.asarray(ps.primary, float), self.Lp)[..., :self.Lp]
        self.theta_m = np.ascontiguousarray(np.concatenate(
            [self.S_m.reshape(self.K, -1), self.P_m.reshape(self.K, -1)], axis=1))


def warm_up(cfg: IdentifyConfig, fs: int, K: int, R: int, N: int):
    """Run every numerical step of a self-calibration once on noise (the first BLAS
    solve and inverse of a process take milliseconds more than the later ones): a
    realtime session calls this before its clock starts."""
    sc = SelfCal(dataclasses.replace(cfg, seconds=0.5), fs, K, R, N)
    rng = np.random.default_rng(0)
    for b in range(int(math.ceil((QUIET_S + 0.5 + 2 * cfg.solve_s + SOLVE_LAG_S) * fs / N))):
        u = sc.aux(b) + 0.1 * rng.standard_normal((K, N))
        # a plant whose loudspeakers reach their microphones (a path to hand over)
        sc.observe(b, rng.standard_normal((R, N)), u, u + rng.standard_normal((K, N)))
        if sc.take_update() is not None:
            return


def placeholder_model(fs: int, K: int, R: int) -> PathSet:
    """A path set of the session's shape (pure delays) to load a controller's compiled
    kernels before any model is measured; never used to control."""
    P = np.zeros((K, R, 32))
    P[..., 16] = 1.0
    S = np.zeros((K, K, 8))
    S[np.arange(K), np.arange(K), 1] = 1.0
    return PathSet(P, S, fs, {'name': 'placeholder'})


# -- offline identification -----------------------------------------------------------------

def identify_offline(plant_paths: PathSet, noise_kind: str, seconds: float, seed: int = 0,
                     cfg: IdentifyConfig | None = None, eta_db: float = -40.0,
                     frame: int = 32):
    """``anc identify``: start-up identification on a simulated plant (control off).
    Returns (model PathSet, the Identified event, per-path misalignment (K, K) dB)."""
    from . import plant

    # the whole ``seconds`` (the lowest target_db: no early stop)
    cfg = dataclasses.replace(cfg or IdentifyConfig(), seconds=float(seconds), target_db=-80.0)
    ps = plant_paths
    total_s = QUIET_S + cfg.seconds + 2 * cfg.solve_s + SOLVE_LAG_S
    n = int(math.ceil(total_s * ps.fs / frame)) * frame
    sig = plant.make_signals(ps, noise_kind, n, seed, eta_db)
    pl = plant.Plant(ps)
    sc = SelfCal(cfg, ps.fs, ps.K, ps.R, frame, truth=lambda b: ps.secondary)
    for b in range(n // frame):
        sl = slice(b * frame, (b + 1) * frame)
        v = sc.aux(b)
        e = pl.error(v, sig.d[:, sl], sig.eta[:, sl])
        sc.observe(b, sig.x[:, sl], v, e)
        upd = sc.take_update()
        if upd is not None:
            ev = [e for e in sc.drain() if isinstance(e, Identified)][-1]
            return upd.paths, ev, misalignment_db(upd.paths.secondary, ps.secondary)
    raise IdentifyError('the identification did not finish (session too short)')
