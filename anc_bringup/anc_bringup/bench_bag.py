"""Bag part of ``make bench``: recorder throughput without loss, and bag size per minute.

A 60 s session of the paper's setup (c_fxlms, frames of 32 at 2 kHz: 62.5 frames/s, each
frame = /clock + 4 frame topics) is written as a bag logged at the session's own pace, then
replayed at increasing rate factors into a fresh ``anc_record``; the highest factor at which
the recorder wrote every message is its sustained lossless throughput.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

FRAME_RATE = 2000 / 32
TARGET = 20.0


def _env() -> dict:
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    env.setdefault('ROS_DOMAIN_ID', str(100 + os.getpid() % 100))
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    return env


def _last_json(text: str, key: str) -> dict:
    for line in reversed(text.splitlines()):
        if line.startswith('{') and key in line:
            return json.loads(line)[key]
    raise RuntimeError(f'no {key} report in:\n{text[-2000:]}')


def make_session_bag(out: Path, seconds: float = 60.0) -> Path:
    from anc_core import engine, pathsets, plant
    from anc_core.controllers import ControllerConfig

    from . import bag, qos, rerun
    from .recorder import TYPES

    ps = pathsets.builtin('room')
    sig = plant.make_signals(ps, 'white', int(seconds * ps.fs), 0)
    res = engine.run(ps, 'c_fxlms', sig, ControllerConfig(), frame_size=32)
    w = bag.BagWriter(out)
    for t in (qos.CLOCK, qos.REFERENCE, qos.DRIVE, qos.DISTURBANCE, qos.ERROR):
        w.add_topic(t, TYPES[t])
    rerun.write_frames(w, res, 32, ps.fs, time.time_ns())
    w.close()
    return out


def record_replay(src: Path, out: Path, rate: float) -> dict:
    env = _env()
    rec = subprocess.Popen(
        [sys.executable, '-m', 'anc_bringup.recorder', '--ros-args', '-p', f'output:={out}',
         '-p', 'topics:=[/clock, /anc/reference, /anc/drive, /anc/disturbance, /anc/error]'],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        t0 = time.perf_counter()
        rp = subprocess.run([sys.executable, '-m', 'anc_bringup.replay', '--ros-args', '-p',
                             f'bag:={src}', '-p', f'rate:={rate}', '-p',
                             'wait_for_subscribers:=1'], env=env, capture_output=True,
                            text=True, timeout=900)
        wall = time.perf_counter() - t0
        rep = _last_json(rp.stdout, 'anc_replay')
        published = rep['published']
    finally:
        rec.send_signal(2)
        text, _ = rec.communicate(timeout=60)
    got = _last_json(text, 'anc_record')
    return {'rate': rate, 'published': sum(published.values()),
            'recorded': got['messages'], 'lost': sum(published.values()) - got['messages'],
            'wall_s': wall, 'play_s': rep['play_s'],
            'frames_per_s': published['/clock'] / max(rep['play_s'], 1e-9),
            'size_bytes': sum(f.stat().st_size for f in out.iterdir())}


def run(report: dict) -> bool:
    with tempfile.TemporaryDirectory(prefix='anc-bagbench-') as tmp:
        src = make_session_bag(Path(tmp) / 'session')
        rows = []
        best = 0.0
        for rate in (10.0, 20.0, 40.0, 80.0, 160.0, 0.0):  # 0: as fast as replay can
            r = record_replay(src, Path(tmp) / f'rec{int(rate)}', rate)
            rows.append(r)
            if r['lost'] == 0:
                best = max(best, r['frames_per_s'] / FRAME_RATE)
            else:
                break
        size_min = rows[0]['size_bytes'] / 1024 / 1024  # a 60 s session
    print('recorder (replayed 60 s session, 5 topics, zstd chunks): ' + '; '.join(
        f'{r["rate"] or "unpaced"}{"x" if r["rate"] else ""}: {r["recorded"]}/'
        f'{r["published"]} messages at {r["frames_per_s"]:.0f} frames/s' for r in rows))
    fps = best * FRAME_RATE
    print(f'recorder sustained without loss: {best:.0f}x the session frame rate '
          f'({fps:.0f} frames/s, {5 * fps:.0f} messages/s; target >= {TARGET:g}x: '
          f'{"met" if best >= TARGET else "NOT met"}); bag size {size_min:.2f} MiB per minute')
    report['recorder'] = {'rows': rows, 'lossless_rate': best, 'frames_per_s': fps,
                          'mib_per_minute': size_min}
    return best >= TARGET
