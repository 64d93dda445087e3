"""The description of a session (``SessionConfig``) and the structured events of its runtime.

``SessionConfig`` is what the simulator (or a real stack's audio I/O) announces on
``/anc/config`` and what a bag records: one typed, validated, versioned class with
``to_json`` / ``from_json``; every reader of ``/anc/config`` uses it. Events (``Swap``,
``GuardTrip``, ``BackOff``, ``Hold``, ``Gap``, ``Rejected``, ``Skipped``, ``Fade``,
``Identified``, ``ChangeDetected``) carry the
frame index they happened at and turn into key-value pairs for ``/diagnostics``
(:meth:`Event.as_dict`), so analysis reads them back without parsing prose.

    >>> cfg = SessionConfig(fs=2000, K=2, R=1, N=32, paths='room', paths_name='room',
    ...                     paths_sha256='ab' * 32)
    >>> SessionConfig.from_json(cfg.to_json()) == cfg
    True
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, ClassVar

VERSION = 1
MODES = ('lockstep', 'realtime')
# The frame size N when the simulator's frame_size is 0 (its default), per mode. Lockstep
# has no latency (a drive plays in the frame it is computed from): 32, the frame of Figs.
# 4-6. A realtime graph plays a drive io_latency_frames x N samples later, so N is the
# loop's latency budget: the smallest frame this 2-core machine holds without deadline
# misses (docs/graph.md, "Latency").
DEFAULT_FRAME = {'lockstep': 32, 'realtime': 6}


def default_frame(mode: str) -> int:
    """The frame size a session of ``mode`` takes by default (:data:`DEFAULT_FRAME`)."""
    if mode not in DEFAULT_FRAME:
        raise SessionError(f'mode must be one of {", ".join(MODES)}, got {mode!r}')
    return DEFAULT_FRAME[mode]


class SessionError(ValueError):
    """A session description that is malformed, of another version, or inconsistent."""


@dataclasses.dataclass(frozen=True)
class SessionConfig:
    """fs, channel counts, frame size, the path set (spec, name, SHA-256), the scenario
    (a primary-path switch), the secondary-path change and the loudspeakers of the plant,
    timing mode,
    noise, seed, length, background level, the reference level, whether
    ``/anc/disturbance`` is published, and the session's source token (the suffix of every
    frame's ``frame_id``, so that frames of another session or publisher are told apart)."""

    fs: int
    K: int
    R: int
    N: int
    paths: str
    paths_name: str
    paths_sha256: str
    scenario: str = ''
    mode: str = 'lockstep'
    noise: str = 'white'
    seed: int = 0
    seconds: float = 60.0
    eta_db: float = -40.0
    reference_rms: tuple = ()
    publish_disturbance: bool = True
    source: str = ''
    secondary_change: str = ''  # the plant's secondary paths change (plant.CHANGE_FORMS)
    # samples by which a drive plays later than the per-sample model of the plant (a
    # realtime graph: io_latency_frames x N); a model of the announced paths includes them
    io_latency: int = 0
    # the plant's loudspeakers (an anc_core.loudspeaker spec; '' = linear) and the reference
    # drive level u_ref their curve sits at (0 = not stated: the set's required drive at
    # reference_rms)
    loudspeaker: str = ''
    loudspeaker_u_ref: float = 0.0
    version: int = VERSION
    extra: dict = dataclasses.field(default_factory=dict)  # keys of newer writers, kept

    @classmethod
    def for_paths(cls, ps, N: int, **kw) -> SessionConfig:
        """The session of path set ``ps`` (its fs, K, R, name and SHA-256) at frames of
        ``N``; ``kw``: the other fields (``paths``: the name it was given by, if not its
        own)."""
        kw.setdefault('paths', ps.name)
        return cls(fs=ps.fs, K=ps.K, R=ps.R, N=int(N), paths_name=ps.name,
                   paths_sha256=ps.digest(), **kw)

    def __post_init__(self):
        for name in ('fs', 'K', 'R', 'N', 'seed', 'io_latency', 'version'):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise SessionError(f'session {name} must be an integer, got {v!r}')
        if self.version != VERSION:
            raise SessionError(f'session description version {self.version} is not '
                               f'supported (this build reads version {VERSION})')
        for name in ('fs', 'K', 'R', 'N'):
            if getattr(self, name) < 1:
                raise SessionError(f'session {name} must be >= 1, got {getattr(self, name)}')
        if self.io_latency < 0:
            raise SessionError(f'session io_latency must be >= 0 samples, got '
                               f'{self.io_latency}')
        if self.mode not in MODES:
            raise SessionError(f'session mode must be one of {", ".join(MODES)}, got '
                               f'{self.mode!r}')
        for name in ('paths', 'paths_name', 'paths_sha256', 'scenario', 'noise', 'source',
                     'secondary_change', 'loudspeaker'):
            if not isinstance(getattr(self, name), str):
                raise SessionError(f'session {name} must be a string, got '
                                   f'{getattr(self, name)!r}')
        if len(self.paths_sha256) != 64:
            raise SessionError(f'session paths_sha256 must be 64 hex digits, got '
                               f'{self.paths_sha256!r}')
        for name in ('seconds', 'eta_db'):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
                raise SessionError(f'session {name} must be a number, got {v!r}')
        if not isinstance(self.reference_rms, (list, tuple)) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool)
                for v in self.reference_rms):
            raise SessionError(f'session reference_rms must be a list of numbers, got '
                               f'{self.reference_rms!r}')
        rms = tuple(float(v) for v in self.reference_rms)
        if rms and (len(rms) != self.R or not all(math.isfinite(v) and v > 0 for v in rms)):
            raise SessionError(f'session reference_rms must be {self.R} finite level(s) > 0, '
                               f'got {list(self.reference_rms)!r}')
        object.__setattr__(self, 'reference_rms', rms)
        object.__setattr__(self, 'seconds', float(self.seconds))
        object.__setattr__(self, 'eta_db', float(self.eta_db))
        if not isinstance(self.publish_disturbance, bool):
            raise SessionError('session publish_disturbance must be true or false')
        from .loudspeaker import LoudspeakerError, parse

        try:
            parse(self.loudspeaker)
        except LoudspeakerError as exc:
            raise SessionError(f'session {exc}') from None
        v = self.loudspeaker_u_ref
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                math.isfinite(v) and v >= 0):
            raise SessionError(f'session loudspeaker_u_ref must be a finite number >= 0, '
                               f'got {v!r}')
        object.__setattr__(self, 'loudspeaker_u_ref', float(v))

    @property
    def period_s(self) -> float:
        return self.N / self.fs

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        extra = d.pop('extra')
        d['reference_rms'] = list(self.reference_rms)
        return {**extra, **d}

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    @classmethod
    def from_dict(cls, d: dict) -> SessionConfig:
        if not isinstance(d, dict):
            raise SessionError('a session description must be a JSON object')
        names = {f.name for f in dataclasses.fields(cls)} - {'extra'}
        required = {f.name for f in dataclasses.fields(cls)
                    if f.default is dataclasses.MISSING and f.default_factory is
                    dataclasses.MISSING}
        missing = sorted(required - set(d))
        if missing:
            raise SessionError(f'session description lacks {missing}')
        kw = {k: d[k] for k in names if k in d}
        kw.setdefault('version', VERSION)
        return cls(**kw, extra={k: v for k, v in d.items() if k not in names})

    @classmethod
    def from_json(cls, text: str) -> SessionConfig:
        try:
            d = json.loads(text)
        except (json.JSONDecodeError, TypeError) as exc:
            raise SessionError(f'session description is not valid JSON ({exc})') from None
        return cls.from_dict(d)


# -- events -------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Event:
    """Something the runtime did or refused, at frame ``frame``."""

    kind: ClassVar[str] = 'event'
    frame: int

    def as_dict(self) -> dict[str, str]:
        d = {'event': self.kind}
        d.update({k: str(v) for k, v in dataclasses.asdict(self).items()})
        return d

    def __str__(self) -> str:
        rest = ', '.join(f'{k} {v}' for k, v in dataclasses.asdict(self).items()
                         if k != 'frame')
        return f'{self.kind} at frame {self.frame}' + (f': {rest}' if rest else '')


@dataclasses.dataclass(frozen=True)
class Swap(Event):
    kind: ClassVar[str] = 'swap'
    old: str = ''
    new: str = ''
    mu: float = 0.0
    warm: bool = False
    changed: str = ''
    resumed: bool = False  # a decoupled controller took back the weights it had before
    mapped: bool = False  # it started from the weights that play the outgoing one's drive
    beside_s: float = 0.0  # it adapted this long beside the outgoing one first (a hand-over)


@dataclasses.dataclass(frozen=True)
class GuardTrip(Event):
    kind: ClassVar[str] = 'guard_trip'
    reason: str = ''
    action: str = ''


@dataclasses.dataclass(frozen=True)
class BackOff(Event):
    kind: ClassVar[str] = 'back_off'
    mu_old: float = 0.0
    mu_new: float = 0.0


@dataclasses.dataclass(frozen=True)
class Hold(Event):
    kind: ClassVar[str] = 'hold'
    reason: str = ''


@dataclasses.dataclass(frozen=True)
class Gap(Event):
    kind: ClassVar[str] = 'gap'
    missing: int = 0


@dataclasses.dataclass(frozen=True)
class Dropped(Event):
    """Realtime: the controller was behind, and ``frames`` reference frames from
    ``frame`` on could no longer play (a newer frame had come past their deadline): they
    were not driven; the controller answers the oldest frame that still can."""

    kind: ClassVar[str] = 'dropped'
    frames: int = 0


@dataclasses.dataclass(frozen=True)
class Rejected(Event):
    kind: ClassVar[str] = 'rejected'
    topic: str = ''
    reason: str = ''


@dataclasses.dataclass(frozen=True)
class Skipped(Event):
    kind: ClassVar[str] = 'skipped_update'
    reason: str = ''


@dataclasses.dataclass(frozen=True)
class Fade(Event):
    kind: ClassVar[str] = 'fade'
    target: float = 1.0
    frames: int = 0


@dataclasses.dataclass(frozen=True)
class Identified(Event):
    """A secondary-path model measured by the controller (:mod:`anc_core.identify`):
    ``reason`` start-up / change / drift, the seconds of data, the taps of S_hat, the SNR
    of the fit (aux noise at the mics over the residual, worst mic), the bulk delays
    (samples), per path s_11, s_12, ... the misalignment in dB that the estimate's own
    covariance predicts (``fit_db``, known without the truth) and the one measured against
    the truth where it is known for metrics (``misalignment_db``; '' in a real stack), the
    change against the controller's model, and whether the controllers are rebuilt on it."""

    kind: ClassVar[str] = 'identified'
    reason: str = ''
    seconds: float = 0.0
    taps: int = 0
    snr_db: float = 0.0
    secondary_delay: int = 0
    primary_delay: int = 0
    fit_db: str = ''  # per path: the misalignment expected from the estimate's covariance
    misalignment_db: str = ''
    change_db: float = 0.0
    rebuild: bool = False


@dataclasses.dataclass(frozen=True)
class ChangeDetected(Event):
    """The model's prediction residual rose by ``rise_db``: the plant changed."""

    kind: ClassVar[str] = 'change_detected'
    rise_db: float = 0.0
    action: str = ''


@dataclasses.dataclass(frozen=True)
class BuildFailed(Event):
    """A controller could not be built on a measured model; ``instead`` drives."""

    kind: ClassVar[str] = 'build_failed'
    algorithm: str = ''
    reason: str = ''
    instead: str = ''


@dataclasses.dataclass(frozen=True)
class IdentifyFailed(Event):
    """An identification found no path from a loudspeaker to its microphone (silent or
    disconnected microphones or loudspeakers): nothing is handed over; ``action``."""

    kind: ClassVar[str] = 'identify_failed'
    reason: str = ''
    action: str = ''


EVENT_TYPES = {c.kind: c for c in (Swap, GuardTrip, BackOff, Hold, Gap, Dropped, Rejected,
                                   Skipped,
                                   Fade, Identified, ChangeDetected, BuildFailed,
                                   IdentifyFailed)}


def event_from_dict(d: dict[str, str]) -> Event:
    """The inverse of :meth:`Event.as_dict` (values come back typed)."""
    cls = EVENT_TYPES.get(d.get('event', ''))
    if cls is None:
        raise SessionError(f'unknown event {d.get("event")!r}')
    kw = {}
    for f in dataclasses.fields(cls):
        if f.name not in d:
            continue
        v = d[f.name]
        t = f.type if isinstance(f.type, str) else getattr(f.type, '__name__', 'str')
        kw[f.name] = (int(v) if t == 'int' else float(v) if t == 'float'
                      else v == 'True' if t == 'bool' else v)
    return cls(**kw)
