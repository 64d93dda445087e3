"""anc_jack_plant: a JACK plant on JACK (a JACK client, not a ROS node), for tests and demos.

Ports: playback in ``spk_1`` .. ``spk_K`` (the loudspeakers), capture out ``ref_1`` ..
``ref_R`` and ``mic_1`` .. ``mic_K`` (the reference sensors and error microphones).
:class:`anc_core.audio.JackPlant` plays a path set's plant at the device rate: the noise, the
primary paths, the loudspeakers through the secondary paths. It runs beside the process
cycle (:class:`~anc_audio.jackio.Ring`): the microphones' block answering a cycle's
loudspeakers plays a cycle later, a period that is part of the plant's latency. It knows the
truth, so it reports NR at the end, as one JSON line ``{"anc_jack_plant": {...}}``, and applies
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

from anc_core import audio, paths, pathsets

from . import jackio

AHEAD = 1  # a microphone block plays the cycle after the loudspeakers' block it answers

def parse(argv):
    ap = argparse.ArgumentParser(prog='anc_jack_plant', description=__doc__.split('\n\n')[0])
    ap.add_argument('--server', default='', help='JACK server name (default: the default)')
    ap.add_argument('--name', default='anc_jack_plant', help='JACK client name')
    ap.add_argument('--paths', default='room', help='path set: built-in, NAME~SEED or .npz')
    ap.add_argument('--noise', default='white', help='white, car, tonal or wav:PATH')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--eta-db', type=float, default=-40.0)
    ap.add_argument('--seconds', type=float, default=60.0, help='0: until stopped')
    ap.add_argument('--secondary-change', default='', help=paths_change_help())
    ap.add_argument('--loudspeaker', default='',
                    help="the loudspeakers' curve: sef:ETA2, tanh:A,B or clip:V at the set's "
                         "reference drive (@Nx, @abs); default linear")
    ap.add_argument('--resampler', default='low_latency', choices=audio.QUALITIES)
    return ap.parse_args(argv)


def paths_change_help() -> str:
    from anc_core.plant import CHANGE_FORMS
    return f'the secondary paths change: {CHANGE_FORMS}'


def run(a) -> dict:
    ps = pathsets.resolve(a.paths)
    if a.seconds < 0:
        raise ValueError(f'--seconds must be >= 0, got {a.seconds}')
    K, R = ps.K, ps.R
    ring = jackio.Ring(a.name, a.server, [f'spk_{k + 1}' for k in range(K)],
                       [f'ref_{r + 1}' for r in range(R)] + [f'mic_{k + 1}' for k in range(K)])
    rate, P = ring.samplerate, ring.blocksize
    cab = audio.JackPlant(ps, rate, P, a.noise, a.seed, a.eta_db, a.secondary_change,
                      a.resampler, loudspeaker=a.loudspeaker)
    done, errors = threading.Event(), []
    total = int(a.seconds * rate / P) if a.seconds else None
    cycles = [0]

    def cycle(spk):
        out = cab.cycle(spk)  # the block of cycle cycles[0] (a gap is answered, in order)
        cycles[0] += 1
        if total is not None and cycles[0] >= total:
            done.set()
        return out

    def failed(exc):
        errors.append(repr(exc))
        done.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    t0 = time.perf_counter()
    worker = threading.Thread(target=jackio.serve, args=(ring, cycle, done, AHEAD, failed),
                              name='anc-plant-ring', daemon=True)
    try:
        ring.activate()
        t_start = time.time()  # cycle 0 runs within a period of this
        cab.clock = lambda: t_start + cycles[0] * P / rate
        worker.start()
        print(json.dumps({'anc_jack_plant_ready': {'rate': rate, 'period': P, 'K': K, 'R': R,
                                              'paths': ps.name}}), flush=True)
        while not done.wait(0.1):
            if not worker.is_alive():
                break
        done.set()
        worker.join(5)
        stats = ring.stats()
    finally:
        ring.close()
    cab.close()
    nr = cab.nr_db()
    d, e = cab.recorded()
    report = {'nr_db': None if nr is None else [round(float(v), 3) for v in nr],
              'seconds': round(d.shape[1] / ps.fs, 3), 'wall_s': round(time.perf_counter()
                                                                       - t0, 3),
              'rate': rate, 'period': P, 'xruns': stats['xruns'], 'paths': ps.name,
              'late_cycles': stats['late'], 'dropped_cycles': stats['dropped'],
              'short_cycles': cab.short,
              'latency_samples': round(cab.latency() + AHEAD * P * ps.fs / rate, 2),
              'secondary_onset': paths.onset(ps.secondary).tolist(),
              'silences': [[round(t, 4), n] for t, n in cab.silences],
              'driven': cab.driven,
              # the window the NR is over (s from the plant's start), and the per-second NR
              # inside it: the report agrees with its own seconds
              'nr_window_s': None if cab.nr_window() is None else
              [round(v / ps.fs, 3) for v in cab.nr_window()],
              'loudspeaker': {**cab.loudspeaker.summary(),
                              **cab.loudspeaker.drive_ratio(cab.played())},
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
        print(f'anc_jack_plant: error: {exc}', file=sys.stderr, flush=True)
        return 2
    print(json.dumps({'anc_jack_plant': report}), flush=True)
    return 1 if report['errors'] else 0


if __name__ == '__main__':
    raise SystemExit(main())
