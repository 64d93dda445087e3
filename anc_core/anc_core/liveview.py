"""The live view's numbers without ROS: running NR, spectra, drive levels, events, status.

``LiveView`` is what the ``anc_view`` node feeds (the node only decodes frames and serves
the messages): a session's ``/anc/config`` (:meth:`LiveView.configure`; a new session's
source resets it), its error, disturbance and drive frames by frame index, the nodes'
status key-values and the controller's structured events. Frames of each kind come in
order; one at or before the newest of its kind is dropped (a frame seen twice, from the
monitor stream and a frame topic at a switch, counts once). It answers with JSON-ready
dicts, one per channel of :data:`CHANNELS`, each with its JSON schema in
:data:`SCHEMAS`; a value that is not finite is ``None`` (JSON has no NaN).

- NR per mic, ``10 log10(sum d^2 / sum e^2)`` over the frames that have both, over the
  last :data:`NR_WINDOW_S` (a whole number of frames) and since the start; the error power
  in dB; the EMSE, E[(e - eta)^2], estimated as the error power over the last second less
  the background level the session announces (``eta_db`` below the disturbance's power:
  the background is independent of what the controller leaves); None without
  ``/anc/disturbance``.
- The error spectrum per mic, and the disturbance's beside it when it is published:
  Welch (``scipy.signal.welch``, Hann, :data:`NPERSEG` samples, half overlap) over the last
  :data:`SPECTRUM_S` seconds, as dB of power spectral density; ``NPERSEG // 2 + 1`` bins
  from 0 to fs / 2 (fewer samples than a segment: no spectrum yet).
- Drive RMS and peak per loudspeaker over the last second, against the controller's
  output limit (from its status), in dB re the limit.
- The status: the controller's algorithm, step, counters and state (``anc_controller``'s,
  or the audio node's when it runs the controller itself); the simulator's deadline
  misses and drive timeouts, or the audio node's late drives and xruns; counts of the
  events by kind (swaps, guard trips, back-offs, holds, identifications, rebuilds on a
  measured model).
- The last :data:`EVENTS_KEPT` events, newest last, with their session time.

Memory is bounded: two seconds of samples per mic and a second of per-frame powers.

    >>> from anc_core.session import SessionConfig
    >>> v = LiveView()
    >>> v.configure(SessionConfig(fs=2000, K=1, R=1, N=100, paths='p', paths_name='p',
    ...                           paths_sha256='0' * 64, eta_db=-300))
    True
    >>> for b in range(20):
    ...     v.disturbance(b, np.ones((1, 100))); v.error(b, 0.1 * np.ones((1, 100)))
    >>> v.nr()['nr_1s_db']
    [20.0]
"""

from __future__ import annotations

import collections
import math

import numpy as np
from scipy import signal

from .session import SessionConfig

NR_WINDOW_S = 1.0  # the running NR's and the drive levels' window
SPECTRUM_S = 2.0  # the spectra's window
NPERSEG = 256  # Welch segment: 129 bins at every fs
EVENTS_KEPT = 50
PENDING = 256  # frames of one of e and d waiting for the other

CHANNELS = ('/anc/view/nr', '/anc/view/spectrum', '/anc/view/drive', '/anc/view/events',
            '/anc/view/status', '/anc/view/config')


def _num(v) -> float | None:
    v = float(v)
    return float(f'{v:.6g}') if math.isfinite(v) else None  # six significant digits


def _db(num, den) -> list:
    with np.errstate(divide='ignore', invalid='ignore'):
        return [_num(v) for v in 10 * np.log10(np.asarray(num) / np.asarray(den))]


def _db1(p) -> list:
    with np.errstate(divide='ignore'):
        return [_num(v) for v in 10 * np.log10(np.asarray(p, dtype=np.float64))]


def _number_or_none(text) -> float | None:
    try:
        v = float(text)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


class LiveView:
    """One session's live numbers (see the module's docstring)."""

    def __init__(self):
        self.cfg: SessionConfig | None = None
        self.controller: dict[str, str] = {}
        self.sim: dict[str, str] = {}
        self.audio: dict[str, str] = {}
        self.events_seen = collections.Counter()
        self.events_list = collections.deque(maxlen=EVENTS_KEPT)
        self.changed = set(CHANNELS)  # channels with news since they were last taken
        self.frames_paired = self.drv_n = 0
        self.buf_n = {'error': 0, 'disturbance': 0}
        self.last_frame = {'error': -1, 'disturbance': -1, 'drive': -1}

    # -- inputs --------------------------------------------------------------------------
    def configure(self, cfg: SessionConfig) -> bool:
        """A session's description: True when it starts a new session (another source, or
        other dimensions), which clears every number; False for the same one again."""
        if self.cfg is not None and (cfg.source, cfg.fs, cfg.K, cfg.N) == (
                self.cfg.source, self.cfg.fs, self.cfg.K, self.cfg.N):
            return False
        self.__init__()
        self.cfg = cfg
        K, fs, N = cfg.K, cfg.fs, cfg.N
        self.window = max(int(round(NR_WINDOW_S * fs / N)), 1)  # frames
        self.ring = np.zeros((self.window, 2, K))  # per frame: sum d^2, sum e^2
        self.ring_n = 0
        self.total = np.zeros((2, K))
        self.frames_paired = 0
        self.pending = {'error': {}, 'disturbance': {}}
        self.spec_len = int(round(SPECTRUM_S * fs))
        self.buf = {'error': np.zeros((K, self.spec_len)),
                    'disturbance': np.zeros((K, self.spec_len))}
        self.buf_n = {'error': 0, 'disturbance': 0}
        self.last_frame = {'error': -1, 'disturbance': -1, 'drive': -1}
        self.drv = np.zeros((self.window, 2, K))  # per frame: sum u^2, max |u|
        self.drv_n = 0
        return True

    def error(self, b: int, e: np.ndarray):
        self._signal('error', b, e)

    def disturbance(self, b: int, d: np.ndarray):
        self._signal('disturbance', b, d)

    def block(self, b: int, e: np.ndarray, d: np.ndarray | None = None,
              u: np.ndarray | None = None):
        """Whole frames b, b + 1, ... of e and (the same frames of) d and u at once, (K,
        frames x N) each: the simulator's monitor stream. The same numbers as feeding them
        frame by frame, at one numpy pass per block."""
        if self.cfg is None:
            return
        K, N = self.cfg.K, self.cfg.N
        for what, a in (('error', e), ('disturbance', d), ('drive', u)):
            if a is None:
                continue
            M = a.shape[1] // N
            skip = min(max(self.last_frame[what] - b + 1, 0), M)  # fed already
            if skip == M:
                continue
            a = a[:, skip * N:M * N]
            f = a.reshape(K, M - skip, N)
            p = np.einsum('kmn,kmn->mk', f, f)  # (frames, K)
            self.last_frame[what] = b + M - 1
            if what == 'drive':
                self._ring('drv', p, np.abs(f).max(axis=2).T)
                self.changed.add('/anc/view/drive')
                continue
            self._push(what, a)
            self._pair(what, b + skip, p)

    def _signal(self, what: str, b: int, a: np.ndarray):
        if self.cfg is None or b <= self.last_frame[what]:
            return  # (frames come in order: an older one was fed already)
        self._push(what, a)
        self.last_frame[what] = b
        self._pair(what, b, np.einsum('kn,kn->k', a, a)[None])

    def _pair(self, what: str, b: int, p: np.ndarray):
        """Frames b, b + 1, ... of ``what`` with their powers ``p`` (frames, K): each one
        whose mate (its error or disturbance) is in counts; the others wait for it."""
        other = 'disturbance' if what == 'error' else 'error'
        mates, mine = self.pending[other], self.pending[what]
        if what == 'error' and not self.cfg.publish_disturbance:
            self.changed.add('/anc/view/nr')
            return  # no disturbance will come: nothing to pair
        pd, pe = [], []
        for i in range(len(p)):
            mate = mates.pop(b + i, None)
            if mate is None:
                mine[b + i] = p[i]
                continue
            pd.append(p[i] if what == 'disturbance' else mate)
            pe.append(mate if what == 'disturbance' else p[i])
        while len(mine) > max(PENDING, len(p)):  # (a block's own frames all wait)
            mine.pop(min(mine))
        self.changed.add('/anc/view/nr')
        if pd:
            pd, pe = np.array(pd), np.array(pe)
            self._ring('ring', pd, pe)
            self.total += (pd.sum(axis=0), pe.sum(axis=0))
            self.changed.add('/anc/view/spectrum')

    def _ring(self, name: str, a: np.ndarray, b: np.ndarray):
        """Rows of (a, b) per frame into the ring ``name`` (the paired powers, or the drive's
        power and peak), the oldest overwritten."""
        count = 'frames_paired' if name == 'ring' else 'drv_n'
        ring, n = getattr(self, name), getattr(self, count)
        m = len(a)
        keep = min(m, self.window)
        idx = (n + np.arange(m - keep, m)) % self.window
        ring[idx, 0] = a[m - keep:]
        ring[idx, 1] = b[m - keep:]
        setattr(self, count, n + m)

    def _push(self, what: str, a: np.ndarray):
        buf, n = self.buf[what], a.shape[1]
        if n >= self.spec_len:
            buf[:] = a[:, -self.spec_len:]
        else:
            buf[:, :-n] = buf[:, n:]
            buf[:, -n:] = a
        self.buf_n[what] = min(self.buf_n[what] + n, self.spec_len)

    def drive(self, b: int, u: np.ndarray):
        if self.cfg is None or b <= self.last_frame['drive']:
            return
        self._ring('drv', np.einsum('kn,kn->k', u, u)[None], np.abs(u).max(axis=1)[None])
        self.last_frame['drive'] = b
        self.changed.add('/anc/view/drive')

    def status(self, name: str, values: dict[str, str]):
        """A node's status key-values (``anc_controller``, ``anc_sim``, ``anc_audio``)."""
        kept = {'anc_controller': self.controller, 'anc_sim': self.sim,
                'anc_audio': self.audio}.get(name)
        if kept is None:
            return
        kept.clear()
        kept.update(values)
        self.changed.add('/anc/view/status')
        if name in ('anc_controller', 'anc_audio'):
            self.changed.add('/anc/view/drive')  # the output limit

    def event(self, values: dict[str, str], text: str = ''):
        """A structured event of the controller (``anc_controller/event`` key-values)."""
        kind = values.get('event', '')
        self.events_seen[kind] += 1
        if kind == 'identified' and values.get('rebuild') == 'True':
            self.events_seen['rebuild'] += 1
        try:
            frame = int(values.get('frame', -1))
        except ValueError:
            frame = -1
        t = frame * self.cfg.N / self.cfg.fs if self.cfg is not None and frame >= 0 else None
        self.events_list.append({'t_s': None if t is None else round(t, 3), 'frame': frame,
                                 'kind': kind, 'text': text or kind,
                                 'fields': {k: v for k, v in values.items()
                                            if k not in ('event', 'frame')}})
        self.changed.update(('/anc/view/events', '/anc/view/status'))

    # -- outputs -------------------------------------------------------------------------
    def t_s(self) -> float | None:
        if self.cfg is None:
            return None
        last = max(self.last_frame.values())
        return None if last < 0 else round((last + 1) * self.cfg.N / self.cfg.fs, 4)

    def nr(self) -> dict:
        K = self.cfg.K if self.cfg else 0
        out = {'t_s': self.t_s(), 'frames': self.frames_paired,
               'window_s': NR_WINDOW_S, 'nr_1s_db': [None] * K, 'nr_total_db': [None] * K,
               'error_db': [None] * K, 'emse_db': [None] * K, 'mean_nr_1s_db': None}
        if self.cfg is None:
            return {**out, 'mics': []}
        if self.frames_paired:
            n = min(self.frames_paired, self.window)
            idx = (self.frames_paired - 1 - np.arange(n)) % self.window
            win = self.ring[idx].sum(axis=0)  # (2, K)
            out['nr_1s_db'] = _db(win[0], win[1])
            out['nr_total_db'] = _db(self.total[0], self.total[1])
            samples = n * self.cfg.N
            pe = win[1] / samples
            out['error_db'] = _db1(pe)
            out['mean_nr_1s_db'] = _num(10 * np.log10(win[0].sum() / win[1].sum())) \
                if win[1].sum() > 0 else None
            if self.cfg.eta_db > -200:  # the background's power, as the simulator sets it
                eta = 10 ** (self.cfg.eta_db / 10) * self.total[0] / (
                    self.frames_paired * self.cfg.N)
                out['emse_db'] = _db1(np.maximum(pe - eta, 1e-15))
        else:  # error frames only (no /anc/disturbance): their power
            n = self.buf_n['error']
            if n:
                out['error_db'] = _db1(np.mean(self.buf['error'][:, -n:][:, -min(
                    n, self.window * self.cfg.N):] ** 2, axis=1))
        out['mics'] = [{'label': f'mic {k + 1}',
                        **{f: out[f][k] for f in ('nr_1s_db', 'nr_total_db', 'error_db',
                                                   'emse_db')}} for k in range(K)]
        return out

    def spectrum(self) -> dict:
        out = {'t_s': self.t_s(), 'window_s': SPECTRUM_S, 'nperseg': NPERSEG,
               'fs': self.cfg.fs if self.cfg else None, 'freq_hz': [], 'mics': []}
        if self.cfg is None or self.buf_n['error'] < NPERSEG:
            return out
        fs = self.cfg.fs
        spectra = {}
        for what in ('error', 'disturbance'):
            n = self.buf_n[what]
            if n >= NPERSEG:
                f, p = signal.welch(self.buf[what][:, -n:], fs=fs, nperseg=NPERSEG, axis=-1)
                spectra[what] = p
        out['freq_hz'] = [round(float(v), 4) for v in f]
        out['mics'] = [{'label': f'mic {k + 1}', 'error_db': _db1(spectra['error'][k]),
                        'disturbance_db': _db1(spectra['disturbance'][k])
                        if 'disturbance' in spectra else None}
                       for k in range(self.cfg.K)]
        return out

    def drive_levels(self) -> dict:
        limit = _number_or_none(self._controller().get('output_limit'))
        out = {'t_s': self.t_s(), 'window_s': NR_WINDOW_S, 'output_limit': limit,
               'rms': [], 'peak': [], 'rms_db_re_limit': [], 'peak_db_re_limit': [],
               'speakers': []}
        if self.cfg is None or not self.drv_n:
            return out
        n = min(self.drv_n, self.window)
        idx = (self.drv_n - 1 - np.arange(n)) % self.window
        rms = np.sqrt(self.drv[idx, 0].sum(axis=0) / (n * self.cfg.N))
        peak = self.drv[idx, 1].max(axis=0)
        out['rms'] = [_num(v) for v in rms]
        out['peak'] = [_num(v) for v in peak]
        if limit:
            with np.errstate(divide='ignore'):
                out['rms_db_re_limit'] = [_num(v) for v in 20 * np.log10(rms / limit)]
                out['peak_db_re_limit'] = [_num(v) for v in 20 * np.log10(peak / limit)]
        else:
            out['rms_db_re_limit'] = out['peak_db_re_limit'] = [None] * len(rms)
        out['speakers'] = [{'label': f'speaker {k + 1}', 'rms': out['rms'][k],
                            'peak': out['peak'][k],
                            'rms_db_re_limit': out['rms_db_re_limit'][k],
                            'peak_db_re_limit': out['peak_db_re_limit'][k]}
                           for k in range(len(rms))]
        return out

    def events(self) -> dict:
        return {'t_s': self.t_s(), 'count': sum(v for k, v in self.events_seen.items()
                                                if k != 'rebuild'),
                'events': list(self.events_list)}

    def _controller(self) -> dict:
        """The controller's status: anc_controller's, or the audio node's when it runs the
        controller in its own process (local mode)."""
        return self.controller or (self.audio if 'algorithm' in self.audio else {})

    def status_msg(self) -> dict:
        c, s, a = self._controller(), self.sim, self.audio

        def count(d, key):
            v = _number_or_none(d.get(key))
            return None if v is None else int(v)

        return {'t_s': self.t_s(), 'session': self.cfg is not None,
                'state': c.get('state', 'waiting for /anc/config' if self.cfg is None
                               else 'waiting for the controller'),
                'algorithm': c.get('algorithm'), 'mu': _number_or_none(c.get('mu')),
                'secondary_model': c.get('secondary_model'),
                'held': c.get('held') == 'True',
                'controller_frames': count(c, 'frames'),
                'guard_trips': count(c, 'guard_trips'), 'back_offs': count(c, 'back_offs'),
                'swaps': count(c, 'swaps'), 'skipped_updates': count(c, 'skipped_updates'),
                'gaps': count(c, 'gaps'), 'rejected': count(c, 'rejected'),
                'late_frames': count(c, 'late_frames'),
                'holds': self.events_seen['hold'],
                'identified': self.events_seen['identified'],
                'rebuilds': self.events_seen['rebuild'],
                'build_failed': self.events_seen['build_failed'],
                'changes_detected': self.events_seen['change_detected'],
                'sim_frames': count(s, 'frames') if s else count(a, 'frames'),
                # the audio node: cycles whose drive was not there in time
                'deadline_misses': count(s, 'deadline_misses') if s
                else count(a, 'late_drives'),
                'drive_timeouts': count(s, 'drive_timeouts'),
                'xruns': count(a, 'xruns'),
                'events': dict(self.events_seen)}

    def config_msg(self) -> dict:
        return {'session': None if self.cfg is None else self.cfg.to_dict(),
                'view': {'nr_window_s': NR_WINDOW_S, 'spectrum_s': SPECTRUM_S,
                         'nperseg': NPERSEG}}

    def message(self, channel: str) -> dict:
        return {'/anc/view/nr': self.nr, '/anc/view/spectrum': self.spectrum,
                '/anc/view/drive': self.drive_levels, '/anc/view/events': self.events,
                '/anc/view/status': self.status_msg,
                '/anc/view/config': self.config_msg}[channel]()


# -- the channels' JSON schemas -------------------------------------------------------------

_NUM = {'type': ['number', 'null']}
_ARR = {'type': 'array', 'items': _NUM}
_T = {'t_s': {**_NUM, 'description': 'session time of the newest frame (s)'}}


def _obj(title: str, props: dict, required=None) -> dict:
    return {'$schema': 'https://json-schema.org/draft/2020-12/schema', 'title': title,
            'type': 'object', 'properties': props,
            'required': sorted(props) if required is None else required}


SCHEMAS = {
    '/anc/view/nr': ('anc.view.NoiseReduction', _obj('noise reduction per microphone', {
        **_T, 'frames': {'type': 'integer'}, 'window_s': {'type': 'number'},
        'nr_1s_db': _ARR, 'nr_total_db': _ARR, 'error_db': _ARR, 'emse_db': _ARR,
        'mean_nr_1s_db': _NUM,
        'mics': {'type': 'array', 'items': _obj('microphone', {
            'label': {'type': 'string'}, 'nr_1s_db': _NUM, 'nr_total_db': _NUM,
            'error_db': _NUM, 'emse_db': _NUM})}})),
    '/anc/view/spectrum': ('anc.view.Spectrum', _obj('Welch spectra per microphone', {
        **_T, 'window_s': {'type': 'number'}, 'nperseg': {'type': 'integer'},
        'fs': {'type': ['integer', 'null']}, 'freq_hz': _ARR,
        'mics': {'type': 'array', 'items': _obj('microphone', {
            'label': {'type': 'string'}, 'error_db': _ARR,
            'disturbance_db': {'type': ['array', 'null'], 'items': _NUM}})}})),
    '/anc/view/drive': ('anc.view.DriveLevels', _obj('drive level per loudspeaker', {
        **_T, 'window_s': {'type': 'number'}, 'output_limit': _NUM, 'rms': _ARR,
        'peak': _ARR, 'rms_db_re_limit': _ARR, 'peak_db_re_limit': _ARR,
        'speakers': {'type': 'array', 'items': _obj('loudspeaker', {
            'label': {'type': 'string'}, 'rms': _NUM, 'peak': _NUM,
            'rms_db_re_limit': _NUM, 'peak_db_re_limit': _NUM})}})),
    '/anc/view/events': ('anc.view.Events', _obj('the newest controller events', {
        **_T, 'count': {'type': 'integer'},
        'events': {'type': 'array', 'items': _obj('event', {
            't_s': _NUM, 'frame': {'type': 'integer'}, 'kind': {'type': 'string'},
            'text': {'type': 'string'}, 'fields': {'type': 'object'}})}})),
    '/anc/view/status': ('anc.view.Status', _obj('controller and I/O status', {
        **_T, 'session': {'type': 'boolean'}, 'state': {'type': 'string'},
        'algorithm': {'type': ['string', 'null']}, 'mu': _NUM,
        'secondary_model': {'type': ['string', 'null']}, 'held': {'type': 'boolean'},
        **{k: {'type': ['integer', 'null']} for k in (
            'controller_frames', 'guard_trips', 'back_offs', 'swaps', 'skipped_updates',
            'gaps', 'rejected', 'late_frames', 'holds', 'identified', 'rebuilds',
            'build_failed', 'changes_detected', 'sim_frames', 'deadline_misses',
            'drive_timeouts', 'xruns')},
        'events': {'type': 'object'}})),
    '/anc/view/config': ('anc.view.Config', _obj('the session configuration', {
        'session': {'type': ['object', 'null']}, 'view': {'type': 'object'}})),
}
