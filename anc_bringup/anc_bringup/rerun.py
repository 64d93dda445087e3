"""``anc rerun``: the recorded session again, with another controller, on identical noise.

The recorded reference x and disturbance d are used as they are (a scenario's path switch
is in d already); the background noise is recovered as eta = e - d - S * u from the
recorded error and drives (exact up to the wire's float32 in lockstep; in realtime mode a
missed drive was played as silence, so eta is approximate there, and a warning says so).
The session is re-simulated by the offline engine, which runs the same controller code as
the graph with the same frame size and gives the same numbers, and written as a new bag
with the original's topics, stamps and QoS. The new bag is written all or nothing: ``out``
is checked before any work, and a failure leaves nothing there (``bag.staged_bag``).
"""

from __future__ import annotations

import json
import pathlib
import sys

import numpy as np
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String

from anc_core.progress import progress_bar

from . import bag, codec, diag, qos, session
from .recorder import FRAME_TOPICS, TYPES


def rerun(src, algorithm: str, out, cfg=None, progress: bool = False) -> dict:
    """``progress``: bars (stderr) for reading, re-simulating and writing."""
    from anc_core import controllers, engine, metrics, pathsets, plant
    from anc_core.controllers import ControllerConfig

    bag.check_new_bag(out)  # before any work: an existing bag is never overwritten
    if algorithm not in controllers.REGISTRY:
        raise controllers.ControllerError(f'unknown algorithm {algorithm!r}: valid ones are '
                                          f'{", ".join(controllers.available())}')
    s = session.load(src, progress=progress)
    c = s.config
    ps = pathsets.resolve(c['paths'], fs=s.fs)
    if ps.digest() != c.get('paths_sha256', ps.digest()):
        raise bag.BagError(f'path set {c["paths"]!r} here differs from the recorded one '
                           f'(hash {c["paths_sha256"][:12]}); cannot re-simulate')
    lost = {t: len(v) for t, v in s.missing.items() if v}
    if lost:
        raise bag.BagError(f'{src}: frames missing in the bag ({lost}); cannot re-simulate')
    if c.get('mode') == 'realtime':
        print('anc rerun: realtime session: eta recovered from e - d - S*u is approximate '
              'where drives were late or missed', file=sys.stderr)
    eta = s.e - s.d - plant.StreamingFIR(ps.secondary)(s.u)
    # The controller node's runtime (clip, guard, back-offs), so that a rerun is what the
    # graph would have done with this controller.
    with progress_bar(total=s.x.shape[1] // s.N, desc=f'rerun {algorithm}', unit='frame',
              disable=not progress, leave=False) as bar:
        res, rt = engine.run_guarded(ps, algorithm, plant.Signals(s.x, s.d, eta),
                                     cfg or ControllerConfig(), frame_size=s.N,
                                     on_frame=lambda b, n: bar.update())
    out = pathlib.Path(out)
    with bag.BagReader(src, verify='read') as r:  # session.load verified the whole file
        topics = dict(r.topics)
        t0 = r.start
    with bag.staged_bag(out) as w:
        nb = _write(w, s, c, src, algorithm, res, rt, topics, t0, progress)
    return {'bag': str(out), 'algorithm': algorithm, 'mu': res.mu, 'frames': nb,
            'guard_trips': rt.stats['guard_trips'],
            'nr_db': [round(float(v), 3) for v in metrics.nr_db(res.d, res.e)],
            'recorded_nr_db': [round(float(v), 3) for v in metrics.nr_db(s.d, s.e)],
            'eta_rms': float(np.sqrt(np.mean(eta ** 2)))}


def _write(w: bag.BagWriter, s, c: dict, src, algorithm: str, res, rt, topics: dict, t0: int,
           progress: bool) -> int:
    new_cfg = {**c, 'rerun_of': str(src), 'algorithm': algorithm}
    for name in (qos.CONFIG, qos.CLOCK, qos.DIAGNOSTICS, *FRAME_TOPICS):
        old = topics.get(name)
        w.add_topic(name, TYPES[name], old.qos if old else [], old.type_hash if old else '')
    w.write(qos.CONFIG, serialize_message(String(data=json.dumps(new_cfg))), t0)
    st = diag.status(diag.CONTROLLER_STATUS, 'rerun', {'algorithm': algorithm,
                                                       'mu': f'{res.mu:g}',
                                                       'guard_trips': rt.stats['guard_trips']})
    w.write(qos.DIAGNOSTICS, serialize_message(diag.array(st)), t0)
    for ev in rt.events:  # the runtime's events, as the node publishes them
        w.write(qos.DIAGNOSTICS, serialize_message(diag.array(diag.event_status(ev))),
                t0 + max(ev.frame, 0) * s.N * 1_000_000_000 // s.fs)
    return write_frames(w, res, s.N, s.fs, t0, progress)


def write_frames(w: bag.BagWriter, res, N: int, fs: int, t0: int,
                 progress: bool = False) -> int:
    """/clock and the four frame topics of an engine run, frame by frame, logged at the
    session's own pace (t0 + stamp): a bag as a realtime recording would be."""
    nb = res.x.shape[1] // N
    for b in progress_bar(range(nb), desc=f'writing {w.file_name}', unit='frame',
                  disable=not progress, leave=False):
        sl = slice(b * N, (b + 1) * N)
        ts = t0 + (b * N * 1_000_000_000) // fs
        w.write(qos.CLOCK, serialize_message(Clock(clock=codec.stamp_of(b * N, fs))), ts)
        for topic, a, fid in ((qos.REFERENCE, res.x, 'reference'), (qos.DRIVE, res.u, 'drive'),
                              (qos.DISTURBANCE, res.d, 'disturbance'),
                              (qos.ERROR, res.e, 'error')):
            w.write(topic, serialize_message(codec.to_msg(a[:, sl], b * N, fs, fid)), ts)
    return nb
