"""``make bench``, the loop on a JACK server: for periods of 48, 96, 192 and 1024 samples at
48 kHz, side by side in one run,

- **idle**: a trivial client alone on a dummy server of that period (a :class:`~.jackio.Ring`
  whose thread copies its input to its output): the xruns this machine gives any client;
- **jack**: the loop, ``anc launch --io jack --jack-server dummy --paths room-far --noise
  white --algorithm c_fxlms`` (the controller identifies its paths): xruns, late drives,
  the loop's latency, NR per mic from the plant;
- **offline**: the same plant and loop code in one thread (``anc_core.audio.run_closed``,
  the rings' period each way), every block in time: the NR the latency allows.

Targets (``CHECK=1`` exits 1 when one is unmet): at 192 samples no xrun; at 48 and 96 no more
than the idle client's. ``python -m anc_audio.bench_jack [--seconds S] [--periods 48,96]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time

import numpy as np

from . import jackio

PERIODS = (48, 96, 192, 1024)
RATE, N = 48000, 32
PATHS, NOISE = 'room-far', 'white'


def idle_xruns(P: int, seconds: float) -> int:
    server = f'anc-bench-idle-{os.getpid()}'
    proc = jackio.start_dummy(server, RATE, P)
    try:
        ring = jackio.Ring('idle', server, ['in_1'], ['out_1'])
        done = threading.Event()
        t = jackio.start(ring, lambda x: x, done)
        time.sleep(seconds)
        done.set()
        t.join(5)
        xruns = ring.stats()['xruns']
        ring.close()
        return xruns
    finally:
        jackio.stop(proc)


def on_jack(P: int, seconds: float) -> dict:
    exe = os.path.join(os.path.dirname(sys.executable), 'anc')
    p = subprocess.run([exe, 'launch', '--io', 'jack', '--jack-server', 'dummy', '--paths',
                        PATHS, '--noise', NOISE, '--algorithm', 'c_fxlms', '--seconds',
                        str(seconds), '--period', str(P)], capture_output=True, text=True,
                       stdin=subprocess.DEVNULL, timeout=seconds + 300)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith('{"nr_db"')]
    if p.returncode or not lines:
        return {'error': (p.stderr.strip().splitlines() or ['?'])[-1][:200]}
    return json.loads(lines[-1])


def offline(P: int, seconds: float) -> list[float]:
    from anc_core import audio, host, pathsets
    from anc_core.bench.audio import CONTROLLER
    from anc_core.session import SessionConfig

    ps = pathsets.builtin(PATHS)
    cab = audio.JackPlant(ps, RATE, P, NOISE, seed=0)
    plan = audio.planned_budget(ps.fs, RATE, P, N, compute_s=P / RATE)
    h = host.ControllerHost(dict(CONTROLLER))
    h.identify_taps = audio.identify_taps(plan['total'] + cab.latency() + P * ps.fs / RATE,
                                          ps.fs)
    h.start(SessionConfig.for_paths(ps, N, source='jack', mode='realtime'))  # the loop's
    audio.run_closed(cab, audio.AudioLoop(h, RATE, P), seconds, ring_periods=1)
    nr = cab.nr_db()
    return [] if nr is None else [round(float(v), 2) for v in nr]


def run(seconds: float = 30.0, periods=PERIODS) -> bool:
    try:
        jackio.jackd()
        jackio.library()
    except jackio.JackError as exc:
        print(f'JACK bench: not run: {exc}')
        return False
    print(f'JACK, dummy backend at {RATE} Hz, {seconds:g} s each; {PATHS} {NOISE}, c_fxlms '
          f'under identify; NR per mic in dB')
    print(f'{"period":>6} {"idle xruns":>10} {"xruns":>6} {"late":>6} {"latency":>8} '
          f'{"NR on JACK":>14} {"NR offline":>14}')
    ok, rows = True, []
    for P in periods:
        idle = idle_xruns(P, seconds)
        r = on_jack(P, seconds)
        nr_off = offline(P, seconds)
        if 'error' in r:
            print(f'{P:>6} {idle:>10} the JACK session failed: {r["error"]}')
            ok = False
            continue
        met = r['xruns'] == 0 if P >= 192 else r['xruns'] <= idle
        ok &= met
        nr = ', '.join(f'{v:.1f}' for v in r['nr_db'] or [])
        print(f'{P:>6} {idle:>10} {r["xruns"]:>6} {r["late_drives"]:>6} '
              f'{r["loop_latency_samples"]:>8.1f} {nr:>14} '
              f'{", ".join(f"{v:.1f}" for v in nr_off):>14}  '
              f'{"met" if met else "NOT met"}')
        rows.append({'period': P, 'idle_xruns': idle, 'nr_offline': nr_off,
                     **{k: r.get(k) for k in ('xruns', 'plant_xruns', 'late_drives',
                                              'cycles', 'loop_latency_samples', 'nr_db',
                                              'cycle_ms_mean', 'cycle_ms_max',
                                              'compute_ms_mean', 'compute_ms_max')}})
    print('targets: no xrun at 192 samples; at 48 and 96 no more than the idle client '
          f'({"met" if ok else "NOT met"})')
    print(json.dumps({'jack': rows}))
    return ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='anc_audio.bench_jack', description=__doc__.split(
        '\n\n')[0])
    ap.add_argument('--seconds', type=float, default=30.0)
    ap.add_argument('--periods', default=','.join(map(str, PERIODS)))
    ap.add_argument('--check', action='store_true', help='exit 1 when a target is unmet')
    a = ap.parse_args(argv)
    ok = run(a.seconds, [int(p) for p in a.periods.split(',')])
    return 1 if a.check and not ok else 0


if __name__ == '__main__':
    np.seterr(all='ignore')
    raise SystemExit(main())
