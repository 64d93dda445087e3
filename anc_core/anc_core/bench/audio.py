"""``make bench``, the audio loop: the converters' round trip (low_latency beside soxr's LQ,
in one run) and the aliasing they let into the band, the loop's latency (co-located and
split), and the process cycle's own cost against the JACK period, for periods of 48, 96,
192 and 1024 samples at 48 kHz (fs 2 kHz, N 32).

The cycle is timed offline: the cabin and the audio node's loop closed in one process
(``anc_core.audio``), c_fxlms on identified paths, 10 s of white noise on `freefield`.
"""

from __future__ import annotations

import collections

import numpy as np

from .. import audio, host, pathsets
from ..session import SessionConfig

PERIODS = (48, 96, 192, 1024)
RATE, FS, N = 48000, 2000, 32
TARGET_CONVERTERS = 4.0  # samples at fs, both directions together
TARGET_ALIAS_DB = -60.0  # a tone's alias in the control band, relative to the tone
# the controller's parameters as the audio node passes them (-1 / '' / 0: the defaults)
CONTROLLER = {'algorithm': 'c_fxlms', 'mu': -1.0, 'L': 160, 'normalized': False,
              'leakage': -1.0, 'adapt_band': '', 'tau': -1, 'whiten': -1, 'model_dir': '',
              'decnet_target': '', 'decnet_update': '',
              'output_limit': 0.0, 'reference_rms': 0.0, 'guard_db': 30.0, 'enabled': True,
              'fade_frames': 8, 'secondary_model': 'identify', 'identify_seconds': 10.0,
              'aux_db': -20.0}


def _cycle_times(ps, P: int, seconds: float) -> np.ndarray:
    p = dict(CONTROLLER, secondary_model='identify', identify_seconds=3.0)
    cab = audio.JackPlant(ps, RATE, P, 'white', seed=0)
    h = host.ControllerHost(p)
    h.identify_taps = audio.identify_taps(
        audio.planned_budget(FS, RATE, P, N)['total'] + cab.latency(), FS)
    h.start(SessionConfig.for_paths(ps, N, source='jack', mode='realtime'))  # the loop's
    loop = audio.AudioLoop(h, RATE, P)
    loop.cycle_s = collections.deque(maxlen=10**6)  # every cycle
    audio.run_closed(cab, loop, seconds)
    return np.asarray(loop.cycle_s)


def run(report, seconds: float = 10.0) -> bool:
    ps = pathsets.builtin('freefield')
    rows, ok = [], True
    alias = audio.aliasing_db(FS, RATE)
    ok = alias['down'] <= TARGET_ALIAS_DB + 0.5
    print(f'aliasing into [0, {audio.BAND:g} fs]: a tone coming down {alias["down"]:.1f} dB, '
          f'the images of one going up {alias["up"]:.1f} dB in all (target '
          f'{TARGET_ALIAS_DB:g} dB coming down: {"met" if ok else "NOT met"})')
    print(f'{"period":>6} {"low_latency":>12} {"soxr LQ":>8} {"loop":>6} {"split":>6} '
          f'{"cycle mean":>11} {"cycle max":>10} {"max/period":>11}')
    for P in PERIODS:
        fast = audio.measure_delay(FS, RATE, 'low_latency', block=P)
        slow = audio.measure_delay(FS, RATE, 'LQ', block=P)
        budget = audio.planned_budget(FS, RATE, P, N)
        split = audio.planned_budget(FS, RATE, P, N, split=True)
        t = _cycle_times(ps, P, seconds)
        period_ms = 1e3 * P / RATE
        frac = 1e3 * float(t.max()) / period_ms
        rows.append({'period': P, 'converters_low_latency': round(fast, 2),
                     'converters_lq': round(slow, 2), 'budget': budget,
                     'split_budget': split,
                     'cycle_mean_ms': round(1e3 * float(t.mean()), 3),
                     'cycle_p99_ms': round(1e3 * float(np.percentile(t, 99)), 3),
                     'cycle_max_ms': round(1e3 * float(t.max()), 3),
                     'max_over_period': round(frac, 2)})
        ok &= fast <= TARGET_CONVERTERS
        print(f'{P:>6} {fast:>12.2f} {slow:>8.2f} {budget["total"]:>6.1f} '
              f'{split["total"]:>6.1f} '
              f'{1e3 * t.mean():>9.2f}ms {1e3 * t.max():>8.2f}ms {frac:>10.2f}x')
    worst = max(r['converters_low_latency'] for r in rows)
    print(f'converters, both directions: at most {worst:.2f} samples at {FS} Hz (target '
          f'{TARGET_CONVERTERS:g}: {"met" if worst <= TARGET_CONVERTERS else "NOT met"}); '
          f'soxr LQ {min(r["converters_lq"] for r in rows):.0f} or more. A cycle longer than '
          f'its period (max/period > 1) is an xrun on a server that waits for it.')
    report['audio'] = rows
    report['audio_aliasing_db'] = alias
    return ok
