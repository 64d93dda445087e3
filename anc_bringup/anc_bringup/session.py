"""A recorded session as arrays: the frames of a bag, decoded and placed by their stamps."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import Image
from std_msgs.msg import String

from anc_core.progress import progress_bar
from anc_core.session import SessionConfig, SessionError, event_from_dict

from . import bag, codec, diag, qos
from .recorder import cdr_string, frame_stamp_ns


@dataclasses.dataclass
class Session:
    config: dict
    fs: int
    N: int
    x: np.ndarray  # (R, n) reference
    d: np.ndarray  # (K, n) disturbance (no control)
    e: np.ndarray  # (K, n) error microphones
    u: np.ndarray  # (K, n) drives as the controller published them
    frames: dict  # topic -> number of frames read
    missing: dict  # topic -> frame indices absent from the bag
    algorithms: list  # [(sample, algorithm, mu)] from the controller's diagnostics
    guard_trips: int
    source: str
    # the self-calibration's events (identified, change_detected), as key-value dicts with
    # the time t_s of their frame
    selfcal: list = dataclasses.field(default_factory=list)


def _frame(reader: bag.BagReader, data: bytes, topic: str, rows: int, N: int, fs: int):
    msg = deserialize_message(data, Image)
    try:
        a = codec.from_msg(msg, rows, N, topic)
    except codec.CodecError as exc:
        raise bag.BagError(f'{reader.file}: malformed frame on {topic}: {exc}') from None
    return codec.sample_index(msg.header.stamp, fs) // N, a


def load(path, progress: bool = False) -> Session:
    """Read a bag recorded from the ANC graph (needs /anc/config and the frame topics);
    ``progress``: a bar of the messages read (stderr)."""
    with bag.BagReader(path) as r:
        cfgs = [json.loads(deserialize_message(m.data, String).data)
                for m in r.messages([qos.CONFIG])]
        if not cfgs:
            raise bag.BagError(f'{r.file}: no /anc/config message: not an ANC session bag')
        cfg = cfgs[-1]
        try:  # the typed session description validates what the bag says
            sc = SessionConfig.from_dict(cfg)
        except SessionError as exc:
            raise bag.BagError(f'{r.file}: /anc/config is not a valid session description '
                               f'({exc})') from None
        fs, N, K, R = sc.fs, sc.N, sc.K, sc.R
        rows = {qos.REFERENCE: R, qos.DISTURBANCE: K, qos.ERROR: K, qos.DRIVE: K}
        frames = {t: {} for t in rows}
        diagnostics = []
        # One pass over the bag for the frames and the diagnostics.
        wanted = [t for t in (*rows, qos.DIAGNOSTICS) if t in r.topics]
        for m in progress_bar(r.messages(wanted), total=sum(r.topics[t].count for t in wanted),
                      desc=f'reading {r.dir.name if r.dir else r.file.name}', unit='msg',
                      disable=not progress, leave=False):
            if m.topic in rows:
                b, a = _frame(r, m.data, m.topic, rows[m.topic], N, fs)
                frames[m.topic][b] = a
            else:
                diagnostics.append(m.data)
        if not frames[qos.REFERENCE]:
            raise bag.BagError(f'{r.file}: no /anc/reference frames')
        nb = max(max(f) for f in frames.values() if f) + 1
        missing = {t: sorted(set(range(nb)) - set(f)) for t, f in frames.items()}
        arrays = {}
        for t, n in rows.items():
            a = np.zeros((n, nb * N))
            for b, fr in frames[t].items():
                a[:, b * N:(b + 1) * N] = fr
            arrays[t] = a
        algorithms, trips, first_status, selfcal = [], 0, None, []
        for data in diagnostics:
            for st in deserialize_message(data, DiagnosticArray).status:
                kv = {v.key: v.value for v in st.values}
                name = diag.canonical(st.name)
                if name == diag.EVENT:  # structured events, see runtime
                    if kv.get('event') == 'swap':
                        ev = event_from_dict(kv)
                        entry = (ev.frame * N, ev.new, ev.mu)
                        if entry not in algorithms:
                            algorithms.append(entry)
                    elif kv.get('event') == 'guard_trip':
                        trips += 1
                    elif kv.get('event') in ('identified', 'change_detected'):
                        selfcal.append({'t_s': int(kv.get('frame', 0)) * N / fs, **kv})
                    continue
                if name != diag.CONTROLLER_STATUS:
                    continue
                trips = max(trips, int(kv.get('guard_trips', 0) or 0))
                if first_status is None and kv.get('algorithm'):
                    first_status = (0, kv['algorithm'],
                                    float(kv['mu']) if kv.get('mu') not in ('', 'None', None)
                                    else None)
    # A bag without swap events (a rerun, an older recording): the status says what ran.
    if not algorithms and first_status is not None:
        algorithms.append(first_status)
    algorithms.sort(key=lambda t: t[0])
    return Session(config=cfg, fs=fs, N=N, x=arrays[qos.REFERENCE],
                   d=arrays[qos.DISTURBANCE], e=arrays[qos.ERROR], u=arrays[qos.DRIVE],
                   frames={t: len(f) for t, f in frames.items()}, missing=missing,
                   algorithms=algorithms, guard_trips=trips, source=str(path),
                   selfcal=selfcal)


def timeline(r: bag.BagReader) -> list[str]:
    """``anc bag info``'s lines on the session time: the span that the frames' own stamps
    cover (first frame to the end of the last one: N samples at fs, from /anc/config), the
    simulated time of the session, beside the recording's log-time Duration (a lockstep
    session is recorded in less wall time than it simulates). Empty for a bag without
    /anc/reference frames."""
    if qos.REFERENCE not in r.topics:
        return []
    fs = N = None
    if qos.CONFIG in r.topics:
        for m in r.messages([qos.CONFIG]):
            try:
                c = json.loads(cdr_string(m.data))
                fs, N = int(c['fs']), int(c['N'])
            except (ValueError, KeyError, TypeError, IndexError):
                pass
    stamps = []
    for m in r.messages([qos.REFERENCE]):
        try:
            stamps.append(frame_stamp_ns(m.data))
        except ValueError:
            pass
    if not stamps:
        return []
    lo, hi = min(stamps), max(stamps)
    if fs and N and fs > 0 and N > 0:
        span = (hi - lo) / 1e9 + N / fs
        how = f'{len(stamps)} frames of {N} samples at {fs} Hz, from their stamps'
    else:
        span = (hi - lo) / 1e9
        how = f'{len(stamps)} frames, first to last stamp (no /anc/config)'
    return [f'Session time:      {span:.3f} s (simulated: {how}; '
            f'{lo / 1e9:.3f} .. {hi / 1e9:.3f} s)']
