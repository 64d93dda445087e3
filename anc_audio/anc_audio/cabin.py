"""anc_cabin: a virtual cabin on JACK (a JACK client, not a ROS node), for tests and demos.

Ports: playback in ``spk_1`` .. ``spk_K`` (the loudspeakers), capture out ``ref_1`` ..
``ref_R`` and ``mic_1`` .. ``mic_K`` (the reference sensors and error microphones). In its
process cycle, :class:`anc_core.audio.Cabin` plays a path set's plant at the device rate:
the noise, the primary paths, the loudspeakers through the secondary paths. It knows the
truth, so it reports NR at the end, as one JSON line ``{"anc_cabin": {...}}``, and applies
``--secondary-change`` (a device latency, a seat moved) when asked.

Ends after ``--seconds`` of audio (0: until SIGINT or SIGTERM). Exit 2 on a bad argument or
no server.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

import numpy as np

from anc_core import audio, paths

from . import jackio


def parse(argv):
    ap = argparse.ArgumentParser(prog='anc_cabin', description=__doc__.split('\n\n')[0])
    ap.add_argument('--server', default='', help='JACK server name (default: the default)')
    ap.add_argument('--name', default='anc_cabin', help='JACK client name')
    ap.add_argument('--paths', default='room', help='path set: built-in, NAME~SEED or .npz')
    ap.add_argument('--noise', default='white', help='white, car, tonal or wav:PATH')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--eta-db', type=float, default=-40.0)
    ap.add_argument('--seconds', type=float, default=60.0, help='0: until stopped')
    ap.add_argument('--secondary-change', default='', help=paths_change_help())
    ap.add_argument('--resampler', default='low_latency', choices=audio.QUALITIES)
    return ap.parse_args(argv)


def paths_change_help() -> str:
    from anc_core.plant import CHANGE_FORMS
    return f'the secondary paths change: {CHANGE_FORMS}'


def run(a) -> dict:
    ps = paths.resolve(a.paths)
    if a.seconds < 0:
        raise ValueError(f'--seconds must be >= 0, got {a.seconds}')
    c = jackio.client(a.name, a.server)
    rate, P = c.samplerate, c.blocksize
    cab = audio.Cabin(ps, rate, P, a.noise, a.seed, a.eta_db, a.secondary_change,
                      a.resampler)
    spk = [c.inports.register(f'spk_{k + 1}') for k in range(ps.K)]
    out = [c.outports.register(f'ref_{r + 1}') for r in range(ps.R)] + \
        [c.outports.register(f'mic_{k + 1}') for k in range(ps.K)]
    done, counts, errors = threading.Event(), {'cycles': 0, 'xruns': 0}, []
    total = int(a.seconds * rate / P) if a.seconds else None

    @c.set_process_callback
    def process(frames):
        if done.is_set() or errors:
            for p in out:
                p.get_array()[:] = 0.0
            return
        try:
            jackio.write(out, cab.cycle(jackio.read(spk, frames)))
        except Exception as exc:  # noqa: BLE001  (reported; the cycle plays silence)
            errors.append(repr(exc))
            done.set()
        counts['cycles'] += 1
        if total is not None and counts['cycles'] >= total:
            done.set()

    @c.set_xrun_callback
    def xrun(delay_usecs):
        counts['xruns'] += 1

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    t0 = time.perf_counter()
    with c:
        print(json.dumps({'anc_cabin_ready': {'rate': rate, 'period': P, 'K': ps.K,
                                              'R': ps.R, 'paths': ps.name}}), flush=True)
        while not done.wait(0.1):
            pass
    cab.close()
    nr = cab.nr_db()
    d, e = cab.recorded()
    report = {'nr_db': None if nr is None else [round(float(v), 3) for v in nr],
              'seconds': round(d.shape[1] / ps.fs, 3), 'wall_s': round(time.perf_counter()
                                                                       - t0, 3),
              'rate': rate, 'period': P, 'xruns': counts['xruns'], 'paths': ps.name,
              'short_cycles': cab.short, 'latency_samples': cab.latency(),
              'secondary_onset': paths.onset(ps.secondary).tolist(),
              'silences': [[round(t, 4), n] for t, n in cab.silences],
              'driven': cab.driven,
              'errors': errors}
    if d.shape[1]:
        report['nr_db_by_second'] = [
            round(float(np.mean(10 * np.log10(np.mean(d[:, i:i + ps.fs] ** 2, axis=1)
                                               / np.mean(e[:, i:i + ps.fs] ** 2, axis=1)))),
                  2) for i in range(0, d.shape[1] - ps.fs + 1, ps.fs)]
    return report


def main(argv=None) -> int:
    a = parse(sys.argv[1:] if argv is None else argv)
    try:
        report = run(a)
    except (ValueError, jackio.JackError, OSError) as exc:
        print(f'anc_cabin: error: {exc}', file=sys.stderr, flush=True)
        return 2
    print(json.dumps({'anc_cabin': report}), flush=True)
    return 1 if report['errors'] else 0


if __name__ == '__main__':
    raise SystemExit(main())
