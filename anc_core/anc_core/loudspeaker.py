"""Nonlinear loudspeakers: a static curve f on each drive before the secondary paths.

The plant with nonlinear loudspeakers is a Hammerstein system,

    e_k = d_k + sum_l s_kl * v_l + eta_k,   v_l = c f(u_l / c),

where c is the curve's scale. The forms, as the nonlinear-ANC literature writes them:

- ``sef:ETA2``: the scaled error function f(y) = integral_0^y exp(-z^2 / (2 eta^2)) dz
  = eta sqrt(pi / 2) erf(y / (sqrt(2) eta)); slope 1 at 0, its knee at about y = eta,
  it never plays more than eta sqrt(pi / 2); ``sef:inf`` is linear;
- ``tanh:A,B``: f(y) = A tanh(B y) (slope A B at 0, range +-A);
- ``clip:V``: f(y) = y, hard-clipped at +-V.

What the curve does depends only on where the drive sits against it, so the level is
stated scale-free: by default c = u_ref, the RMS drive that the session needs (the
reference level times sqrt(primary / direct secondary energy):
:func:`anc_core.levels.required_drive_rms`, the same figure that sets the default
output limit), so the slope is 1 at small drives and the knee sits at the same place on any
path gain and reference level. A suffix moves it: ``@2x`` drives the curve at twice that
level (c = u_ref / 2), ``@abs`` takes f as written (c = 1), ``@abs:U`` puts c = U.

    >>> ls = parse('sef:0.5').resolved(u_ref=0.25)
    >>> v = ls.apply(u)                   # (K, N) -> (K, N), the drives the speakers play
    >>> ls.summary()                      # form, parameters, u_ref, scale (summary.json)

The curve is evaluated by :func:`anc_core.kernels.speaker_frame` (the plant, frame by
frame and in the fused loops alike, so both give the same bits); :meth:`inverse` is the
memoryless inverse that the ``oracle_inverse`` bound plays.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

FORMS = ('linear', 'sef', 'tanh', 'clip')
KIND = {'linear': 0, 'sef': 1, 'tanh': 2, 'clip': 3}  # the kernels' codes
SPEC_HELP = ("'' or linear, sef:ETA2 (ETA2 > 0 or inf), tanh:A,B (A, B > 0) or clip:V "
             "(V > 0), optionally followed by @Nx (drive at N x u_ref), @abs (f as written) "
             "or @abs:U (curve scale U)")
# an inverse asked for a value at the edge of f's range gets this fraction of the edge
EDGE = 1.0 - 1e-6


class LoudspeakerError(ValueError):
    """A loudspeaker spec that does not parse or has out-of-range parameters."""


@dataclasses.dataclass(frozen=True)
class Loudspeaker:
    """One curve for every loudspeaker of the plant.

    ``form`` one of :data:`FORMS`; ``params`` its parameters (sef: eta^2; tanh: A, B; clip:
    V); ``level``: the drive level against the curve relative to u_ref (c = u_ref / level);
    ``absolute``: the curve scale c itself (then u_ref does not matter); ``u_ref``: the
    session's reference drive level, None until resolved."""

    form: str = 'linear'
    params: tuple = ()
    level: float = 1.0
    absolute: float | None = None
    u_ref: float | None = None
    text: str = ''

    def __post_init__(self):
        if self.form not in FORMS:
            raise LoudspeakerError(f'loudspeaker form {self.form!r}: expected one of '
                                   f'{", ".join(FORMS)}')
        want = {'linear': 0, 'sef': 1, 'tanh': 2, 'clip': 1}[self.form]
        p = tuple(float(v) for v in self.params)
        if len(p) != want:
            raise LoudspeakerError(f'loudspeaker {self.form} takes {want} parameter(s), got '
                                   f'{len(p)}')
        for v in p:
            if math.isnan(v) or v <= 0 or (math.isinf(v) and self.form != 'sef'):
                also = ' (eta^2 may be inf)' if self.form == 'sef' else ''
                raise LoudspeakerError(f'loudspeaker {self.form}: parameters must be finite '
                                       f'numbers > 0{also}, got {list(p)}')
        object.__setattr__(self, 'params', p)
        for name in ('level', 'absolute', 'u_ref'):
            v = getattr(self, name)
            if v is None and name != 'level':
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and v > 0):
                raise LoudspeakerError(f'loudspeaker {name} must be a finite number > 0, '
                                       f'got {v!r}')
            object.__setattr__(self, name, float(v))

    # -- what it is ----------------------------------------------------------------------
    @property
    def linear(self) -> bool:
        """True where the curve is the identity (no form, or sef with eta^2 = inf)."""
        return self.form == 'linear' or (self.form == 'sef' and math.isinf(self.params[0]))

    @property
    def eta(self) -> float:
        """The SEF's eta (sqrt of eta^2); inf for the others' linear limit."""
        return math.sqrt(self.params[0]) if self.form == 'sef' else math.inf

    @property
    def scale(self) -> float:
        """The curve's scale c (absolute drive units): v = c f(u / c)."""
        if self.absolute is not None:
            return self.absolute
        if self.u_ref is None:
            raise LoudspeakerError(f'loudspeaker {self.spec()!r}: its level is relative to '
                                   f'u_ref, which is not resolved yet')
        return self.u_ref / self.level

    @property
    def knee(self) -> float:
        """Where the curve bends, in drive units: c eta (sef), c / B (tanh), c V (clip);
        inf when linear."""
        if self.linear:
            return math.inf
        c = self.scale
        if self.form == 'sef':
            return c * self.eta
        if self.form == 'tanh':
            return c / self.params[1]
        return c * self.params[0]

    @property
    def peak(self) -> float:
        """The largest drive the loudspeaker can play (inf when linear)."""
        if self.linear:
            return math.inf
        c = self.scale
        if self.form == 'sef':
            return c * self.eta * math.sqrt(math.pi / 2)
        return c * self.params[0]

    def range_clip(self) -> Loudspeaker:
        """The curve after its exact inverse, f(f^-1(u)), as one curve: the identity up to
        the loudspeaker's largest output ``peak``, clipped there (a clip curve of the same
        scale; a clip or a linear curve is its own)."""
        if self.linear or self.form == 'clip':
            return self
        return dataclasses.replace(self, form='clip', params=(self.peak / self.scale,),
                                   level=1.0, absolute=self.scale, u_ref=None, text='')

    def resolved(self, u_ref: float) -> Loudspeaker:
        """The same curve placed against the session's reference drive level ``u_ref``."""
        return dataclasses.replace(self, u_ref=float(u_ref))

    def spec(self) -> str:
        """The canonical text (parse(spec()) == self, unresolved)."""
        if self.form == 'linear':
            return 'linear'
        p = ','.join(_num(v) for v in self.params)
        suffix = ''
        if self.absolute is not None:
            suffix = '@abs' if self.absolute == 1.0 else f'@abs:{_num(self.absolute)}'
        elif self.level != 1.0:
            suffix = f'@{_num(self.level)}x'
        return f'{self.form}:{p}{suffix}'

    def absolute_spec(self) -> str:
        """The resolved curve as a spec with its scale written out (``@abs:C``, C to full
        precision): ``parse(absolute_spec())`` plays the same curve with no u_ref to know,
        so it can travel where only text goes (a cache key, another process)."""
        if self.linear:
            return 'linear'
        return f'{self.form}:{",".join(_num(v) for v in self.params)}@abs:{self.scale!r}'

    def summary(self) -> dict:
        """form, parameters, level and scale, for summary.json and /anc/config."""
        out = {'spec': self.spec(), 'form': self.form, 'params': list(self.params),
               'linear': self.linear}
        if self.absolute is not None:
            out['absolute_scale'] = self.absolute
        else:
            out['level'] = self.level
        if self.u_ref is not None:
            out['u_ref'] = self.u_ref
        if self.absolute is not None or self.u_ref is not None:
            out['scale'] = self.scale
            out['knee'] = None if self.linear else self.knee
            out['peak'] = None if self.linear else self.peak
        return out

    def drive_ratio(self, u: np.ndarray) -> dict:
        """Where drives u (K, n) sat against the curve: RMS(u) / knee (the literature's
        RMS(u) / (eta u_ref) for sef) and the peak |u| over the loudspeaker's peak."""
        u = np.asarray(u, dtype=np.float64)
        with np.errstate(over='ignore', invalid='ignore'):  # a diverged run's drives
            rms = float(np.sqrt(np.mean(u ** 2))) if u.size else 0.0
            top = float(np.max(np.abs(u))) if u.size else 0.0
        if self.linear:
            return {'drive_rms': rms, 'rms_over_knee': 0.0, 'peak_over_max': 0.0}
        return {'drive_rms': rms, 'rms_over_knee': rms / self.knee,
                'peak_over_max': top / self.peak}

    # -- the curve -------------------------------------------------------------------------
    def kernel_args(self) -> tuple[int, np.ndarray]:
        """(kind, params) for :func:`anc_core.kernels.speaker_frame`: kind 0 = linear,
        params [c, a, b, 1 / c] (a, b: eta, V or A, B)."""
        if self.linear:
            return 0, np.array([1.0, 1.0, 1.0, 1.0])
        c = self.scale
        a = self.eta if self.form == 'sef' else self.params[0]
        b = self.params[1] if self.form == 'tanh' else 1.0
        return KIND[self.form], np.array([c, a, b, 1.0 / c])

    def apply(self, u: np.ndarray) -> np.ndarray:
        """v = c f(u / c), elementwise (any shape)."""
        from . import kernels

        u = np.asarray(u, dtype=np.float64)
        if self.linear:
            return u.copy()
        kind, par = self.kernel_args()
        flat = np.ascontiguousarray(u.reshape(1, -1))
        out = np.empty_like(flat)
        kernels.speaker_frame(kind, par, flat, out, 0, flat.shape[1])
        return out.reshape(u.shape)

    def inverse(self, v: np.ndarray) -> np.ndarray:
        """u with c f(u / c) = v: v clipped to within :data:`EDGE` of the loudspeaker's
        range first (beyond it nothing can be played)."""
        from . import kernels

        v = np.asarray(v, dtype=np.float64)
        if self.linear:
            return v.copy()
        kind, par = self.kernel_args()
        flat = np.ascontiguousarray(v.reshape(1, -1))
        out = np.empty_like(flat)
        kernels.speaker_inverse_frame(kind, par, flat, out, 0, flat.shape[1])
        return out.reshape(v.shape)

    def slope(self, u: np.ndarray) -> np.ndarray:
        """df/du at u (1 at small drives for sef and clip, A B for tanh)."""
        u = np.asarray(u, dtype=np.float64)
        if self.linear:
            return np.ones_like(u)
        c = self.scale
        y = u / c
        if self.form == 'sef':
            return np.exp(-y ** 2 / (2 * self.params[0]))
        if self.form == 'tanh':
            A, B = self.params
            return A * B / np.cosh(B * y) ** 2
        return (np.abs(y) < self.params[0]).astype(np.float64)


LINEAR = Loudspeaker()


def _num(v: float) -> str:
    """v as short as it reads back exactly."""
    if math.isinf(v):
        return 'inf'
    short = f'{v:g}'
    return short if float(short) == v else repr(v)


def _number(text: str, what: str, spec: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise LoudspeakerError(f'loudspeaker {spec!r}: {what} {text!r} is not a number '
                               f'(expected {SPEC_HELP})') from None
    if math.isnan(v):
        raise LoudspeakerError(f'loudspeaker {spec!r}: {what} is NaN')
    return v


def parse(text) -> Loudspeaker:
    """A loudspeaker spec (:data:`SPEC_HELP`) -> :class:`Loudspeaker` (unresolved)."""
    if isinstance(text, Loudspeaker):
        return text
    if text is None:
        return LINEAR
    if not isinstance(text, str):
        raise LoudspeakerError(f'loudspeaker must be a string ({SPEC_HELP}), got {text!r}')
    spec = text.strip()
    if spec in ('', 'linear'):
        return dataclasses.replace(LINEAR, text=spec)
    body, _, where = spec.partition('@')
    form, sep, args = body.partition(':')
    form = form.strip().lower()
    if form not in FORMS or form == 'linear' or not sep:
        raise LoudspeakerError(f'loudspeaker {spec!r}: unknown form {form!r} (expected '
                               f'{SPEC_HELP})')
    params = tuple(_number(a.strip(), 'parameter', spec) for a in args.split(','))
    level, absolute = 1.0, None
    where = where.strip()
    if '@' in spec and not where:
        raise LoudspeakerError(f'loudspeaker {spec!r}: nothing after @ (expected {SPEC_HELP})')
    if where == 'abs':
        absolute = 1.0
    elif where.startswith('abs:'):
        absolute = _number(where[4:], 'absolute scale', spec)
    elif where:
        if not where.endswith('x'):
            raise LoudspeakerError(f'loudspeaker {spec!r}: level {where!r} must be Nx (N '
                                   f'times u_ref), abs or abs:U')
        level = _number(where[:-1], 'level', spec)
    try:
        return Loudspeaker(form, params, level, absolute, text=spec)
    except LoudspeakerError as exc:
        why = str(exc).removeprefix('loudspeaker ')
        raise LoudspeakerError(f'loudspeaker {spec!r}: {why}') from None


def for_session(session, ps) -> Loudspeaker:
    """The plant's loudspeaker of a session (``SessionConfig``): its spec resolved at the
    u_ref the session states, or at the set's required drive for the session's reference
    level when it states none."""
    ls = parse(getattr(session, 'loudspeaker', ''))
    if ls.linear or ls.absolute is not None:
        return ls
    u_ref = float(getattr(session, 'loudspeaker_u_ref', 0.0) or 0.0)
    if u_ref <= 0:
        u_ref = reference_drive(ps, session.reference_rms or None)
    return ls.resolved(u_ref)


def reference_drive(ps, reference_rms=None) -> float:
    """u_ref of path set ``ps`` at a reference level: the RMS drive the session needs."""
    from .levels import required_drive_rms

    return float(required_drive_rms(ps, reference_rms))


UNIT_STEP_DB = 0.25  # the grid of a network's curve scale (see unit_curve)


def unit_curve(ls, reference_level: float = 1.0):
    """The loudspeaker curve ``ls`` (a spec or a resolved :class:`Loudspeaker`, in the
    session's units) as a network trained for a unit reference sees it: an absolute curve
    of scale c / r (c the curve's scale, r = ``reference_level``, the level the network is
    set to, :func:`anc_core.controllers.reference_level`), the scale on a grid of
    UNIT_STEP_DB (so that reference levels measured on different stretches of one noise,
    a fraction of a percent apart, find the same trained network; the network is trained
    over a range of levels 16 dB wide around it); None for a linear or unknown curve. The
    networks scale with the reference (their input and output levels follow it), and so
    does the default u_ref-relative curve: sessions at any reference level get the same
    one."""
    if ls is None:
        return None
    ls = parse(ls)
    if ls.linear:
        return None
    if ls.absolute is None and ls.u_ref is None:
        raise LoudspeakerError(f'loudspeaker {ls.spec()!r}: resolve it at a u_ref first')
    db = 20.0 * math.log10(ls.scale / float(reference_level))
    c = 10.0 ** (round(db / UNIT_STEP_DB) * UNIT_STEP_DB / 20.0)
    return dataclasses.replace(ls, level=1.0, absolute=float(f'{c:.9g}'), u_ref=None,
                               text='')
