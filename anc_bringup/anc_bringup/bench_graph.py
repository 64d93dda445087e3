"""Graph part of ``make bench``: lockstep realtime factor (K = 2 and K = 8, and with the
live view beside the graph against without it, side by side), per-frame
controller compute time against the frame period, realtime-mode deadline misses (also while
a swap's model trains), the start-up time of ``anc launch`` to the first drive, and each
node's peak resident memory in a 600-s session."""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
import yaml

from anc_bringup import launcher
from anc_core import controllers, pathsets, plant
from anc_core.controllers import ControllerConfig

ALGS = ('off', 'dc_fxlms', 'c_fxlms', 'inverse_fxlms', 'decnet_lms')
TARGET_K8 = 10.0  # lockstep graph, c_fxlms on cabin8 (K = 8), x real time


def session(sim: dict, ctrl: dict, timeout: float = 600, view: bool = False) -> dict:
    """The simulator's report of a lockstep or realtime session of the two nodes; ``view``:
    with ``anc_view`` beside them (port 0), which the simulator waits for."""
    f = tempfile.NamedTemporaryFile('w', suffix='.yaml', delete=False)
    with f:
        yaml.safe_dump({'anc_sim': {'ros__parameters': {
                            **sim, **({'monitors': 1} if view else {})}},
                        'anc_controller': {'ros__parameters': ctrl},
                        'anc_view': {'ros__parameters': {'port': 0}}}, f)
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    env.setdefault('ROS_DOMAIN_ID', str(100 + os.getpid() % 100))
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    args = ['--ros-args', '--params-file', f.name]
    v = subprocess.Popen([sys.executable, '-m', 'anc_bringup.view', *args], env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) if view else None
    c = subprocess.Popen([sys.executable, '-m', 'anc_controller_node.controller_node', *args],
                         env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    s = subprocess.Popen([sys.executable, '-m', 'anc_sim_node.sim_node', *args], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        out, _ = s.communicate(timeout=timeout)
    finally:
        for p in (s, c, v):
            launcher.stop(p, 10)
        os.unlink(f.name)
    lines = [json.loads(x) for x in out.splitlines() if x.startswith('{"nr_db"')]
    if not lines:
        raise RuntimeError('the simulator reported nothing')
    return lines[-1]


VIEW_TARGET = 0.10  # lockstep speed with the live view on: at most 10 % below it off


def view_overhead(seconds: float = 60.0, pairs: int = 8) -> dict:
    """Lockstep c_fxlms on room with and without ``anc_view`` beside the graph, in pairs
    whose order alternates (off-on, on-off, ...: a drift of the machine's speed, or a
    cost that the first or second session of a pair pays, hits both alike): the median of
    the pairs' slowdowns, with their quartiles. A single session's speed spreads by about
    +-20 % on the 2-core machine, so one pair says little; the median of 8 pairs of 60-s
    sessions (each about 3 s of wall time) is what the target is judged on."""
    off, on = [], []
    for i in range(pairs):
        for view in ((False, True) if i % 2 == 0 else (True, False)):
            r = session({'seconds': seconds}, {'algorithm': 'c_fxlms'}, view=view)
            (on if view else off).append(r['realtime_factor'])
    loss = [1 - a / b for a, b in zip(on, off, strict=True)]
    q1, med, q3 = np.percentile(loss, [25, 50, 75])
    print(f'lockstep graph with the live view, c_fxlms, {seconds:g} s, frame 32 ({pairs} '
          f'pairs, order alternating): off {statistics.median(off):.1f}x, on '
          f'{statistics.median(on):.1f}x real time (medians); slowdown with the view '
          f'{100 * med:.1f} % (median of the pairs; quartiles {100 * q1:.1f} .. '
          f'{100 * q3:.1f} %; target <= {100 * VIEW_TARGET:.0f} %: '
          f'{"met" if med <= VIEW_TARGET else "NOT met"})')
    return {'off_rtf': off, 'on_rtf': on, 'slowdowns': loss, 'slowdown': float(med),
            'quartiles': [float(q1), float(q3)]}


def frame_times(alg: str, seconds: float = 10.0, N: int = 32) -> np.ndarray:
    """Wall time of drive + adapt per frame, as the node calls them (seconds)."""
    ps = pathsets.builtin('room')
    sig = plant.make_signals(ps, 'white', int(seconds * ps.fs), 0)
    ctrl = controllers.make(alg, ControllerConfig(), ps)
    p = plant.Plant(ps)
    out = []
    for b0 in range(0, sig.x.shape[1] - N + 1, N):
        sl = slice(b0, b0 + N)
        t0 = time.perf_counter()
        u = ctrl.drive(sig.x[:, sl])
        t1 = time.perf_counter()
        e = p.error(u, sig.d[:, sl], sig.eta[:, sl])
        t2 = time.perf_counter()
        ctrl.adapt(e)
        out.append((t1 - t0) + (time.perf_counter() - t2))
    return np.array(out)


def run(report: dict, realtime_seconds: float = 60.0) -> bool:
    os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
    period = 32 / 2000
    ok = True
    lock = {}
    for alg in ('c_fxlms', 'decnet_lms'):
        r = [session({'seconds': 60.0}, {'algorithm': alg}) for _ in range(3)]
        lock[alg] = statistics.median(x['realtime_factor'] for x in r)
    print('lockstep graph, 60 s, frame 32 (median of 3): ' + ', '.join(
        f'{a} {v:.1f}x real time' for a, v in lock.items())
        + f' (target >= 20x for c_fxlms: {"met" if lock["c_fxlms"] >= 20 else "NOT met"})')
    ok &= lock['c_fxlms'] >= 20
    # The same graph at K = 8 (cabin8: frames of 8 channels, Lp 256, Ls 64).
    r = [session({'seconds': 60.0, 'paths': 'cabin8'}, {'algorithm': 'c_fxlms'})
         for _ in range(3)]
    lock['c_fxlms@cabin8'] = k8 = statistics.median(x['realtime_factor'] for x in r)
    print(f'lockstep graph at K = 8 (cabin8), c_fxlms, 60 s, frame 32 (median of 3): '
          f'{k8:.1f}x real time (target >= {TARGET_K8:g}x: '
          f'{"met" if k8 >= TARGET_K8 else "NOT met"})')
    ok &= k8 >= TARGET_K8
    report['view'] = vo = view_overhead()
    ok &= vo['slowdown'] <= VIEW_TARGET
    comp = {}
    for alg in ALGS:
        t = frame_times(alg)
        comp[alg] = {'p50_ms': 1e3 * float(np.percentile(t, 50)),
                     'p99_ms': 1e3 * float(np.percentile(t, 99))}
    print(f'per-frame controller compute (drive + adapt, frame 32, period '
          f'{1e3 * period:.0f} ms):')
    for alg, v in comp.items():
        frac = v['p99_ms'] / (1e3 * period)
        print(f'  {alg:<14} p50 {v["p50_ms"]:.3f} ms  p99 {v["p99_ms"]:.3f} ms  '
              f'({100 * frac:.1f} % of the period; target < 20 %: '
              f'{"met" if frac < 0.2 else "NOT met"})')
        ok &= frac < 0.2
    rt = {}
    for alg in ('c_fxlms', 'decnet_lms'):
        # the realtime default: one frame of latency at the default frame (decnet_lms's
        # default decoupler keeps each direct path, so it runs with the latency)
        lat = 1
        rt[alg] = session({'seconds': realtime_seconds, 'mode': 'realtime',
                           'io_latency_frames': lat},
                          {'algorithm': alg}, timeout=realtime_seconds * 3 + 120)
        print(f'realtime mode {realtime_seconds:g} s, {alg}, io_latency_frames {lat}: '
              f'deadline misses '
              f'{rt[alg]["deadline_misses"]} of {rt[alg]["frames"]} frames (clock slips '
              f'{rt[alg].get("clock_slips", 0)}), NR '
              f'{rt[alg]["nr_db"]} dB (target 0 misses: '
              f'{"met" if rt[alg]["deadline_misses"] == 0 else "NOT met"})')
        ok &= rt[alg]['deadline_misses'] == 0
    report.update({'lockstep_rtf': lock, 'frame_compute_ms': comp, 'realtime': rt})
    report['training_swap'] = ts = training_swap(realtime_seconds)
    ok &= (ts['deadline_misses'] == 0 and ts['controller_peak_mb'] < 250
           and ts['algorithm'] == 'decnet_lms')
    report['startup_and_memory'] = sm = startup_and_memory()
    pk = sm['peak_mb']
    ok &= (sm['first_drive_s'] < 2.0 and pk['controller_600s'] < 250
           and pk['simulator_600s'] < pk['simulator_1s'] + SIM_GROWTH_MB)
    return ok


# The simulator draws its signals in blocks of plant.BLOCK_S seconds and keeps running
# sums for its report: a long session may hold one block more than a 1-s one (x, d, eta:
# (R + 2K) x 240 000 float64 = 9.6 MB on `room`) plus the temporaries of drawing it.
SIM_GROWTH_MB = 64


def _hwm_mb(pid: str) -> float | None:
    try:
        for line in open(f'/proc/{pid}/status'):
            if line.startswith('VmHWM:'):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def _launch_watch(args: list[str]) -> dict:
    """Run ``anc launch ARGS``: the time from the command to the first drive (the
    controller logs its first swap, to the initial controller, at its first drive, stamped
    with the wall clock), and the peak resident memory of each node, read from /proc."""
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    t0 = time.time()
    p = subprocess.Popen([sys.executable, '-m', 'anc_core.cli', 'launch', *args], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    reader = __import__('threading').Thread(target=lambda: lines.extend(p.stdout), daemon=True)
    reader.start()
    peaks, names = {}, {}
    while p.poll() is None:
        kids = subprocess.run(['pgrep', '-P', str(p.pid)], capture_output=True,
                              text=True).stdout.split()
        for k in kids:
            if k not in names:
                try:
                    cmd = open(f'/proc/{k}/cmdline').read().split('\0')
                    names[k] = 'controller' if 'controller' in cmd[2] else 'simulator'
                except (OSError, IndexError):
                    continue
            v = _hwm_mb(k)
            if v:
                peaks[names[k]] = max(peaks.get(names[k], 0.0), v)
        time.sleep(0.1)
    reader.join(5)
    first = float('inf')
    for line in lines:
        if '[anc_controller]' in line and 'swap at frame 0' in line:
            first = float(line.split('[')[2].split(']')[0]) - t0  # [LEVEL] [epoch] [node]
            break
    return {'peak_mb': peaks, 'wall_s': time.time() - t0, 'first_drive_s': first}


def startup_and_memory() -> dict:
    """Start-up of `anc launch` to the first drive (model cached), and peak memory of the
    nodes in a 1-s and a 600-s lockstep decnet_lms session."""
    _launch_watch(['--seconds', '1', '--algorithm', 'decnet_lms'])  # warm the caches
    s1 = [_launch_watch(['--seconds', '1', '--algorithm', 'decnet_lms']) for _ in range(3)]
    first = statistics.median(r['first_drive_s'] for r in s1)
    long = _launch_watch(['--seconds', '600', '--algorithm', 'decnet_lms'])
    peak = {'controller_1s': max(r['peak_mb'].get('controller', 0) for r in s1),
            'simulator_1s': max(r['peak_mb'].get('simulator', 0) for r in s1),
            'controller_600s': long['peak_mb'].get('controller', 0),
            'simulator_600s': long['peak_mb'].get('simulator', 0)}
    print(f'anc launch, decnet_lms cached: first drive {first:.2f} s after the command '
          f'(median of 3; target < 2 s: {"met" if first < 2 else "NOT met"})')
    sim_ok = peak['simulator_600s'] < peak['simulator_1s'] + SIM_GROWTH_MB
    print(f'peak resident memory: controller {peak["controller_1s"]:.0f} MB (1-s session), '
          f'{peak["controller_600s"]:.0f} MB (600-s; target < 250 MB: '
          f'{"met" if peak["controller_600s"] < 250 else "NOT met"}); simulator '
          f'{peak["simulator_1s"]:.0f} MB (1-s), {peak["simulator_600s"]:.0f} MB (600-s; '
          f'target < the 1-s session + {SIM_GROWTH_MB} MB: '
          f'{"met" if sim_ok else "NOT met"})')
    return {'first_drive_s': first, 'peak_mb': peak}


def training_swap(seconds: float = 60.0, at_s: float = 8.0) -> dict:
    """A realtime c_fxlms session with an empty model cache and, ``at_s`` seconds after the
    nodes start, a swap to decnet_lms, whose DecNet must train first: deadline misses while
    it trains, the frame the swap landed at, and the controller's peak memory."""
    from anc_bringup import paramtool

    env = dict(os.environ, PYTHONUNBUFFERED='1')
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    with tempfile.TemporaryDirectory(prefix='anc-empty-cache-') as cache:
        env['ANC_CACHE_DIR'] = cache
        c = subprocess.Popen([sys.executable, '-m', 'anc_controller_node.controller_node'],
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True)
        s = subprocess.Popen([sys.executable, '-m', 'anc_sim_node.sim_node', '--ros-args',
                              '-p', f'seconds:={float(seconds)}', '-p', 'mode:=realtime'],
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True)
        try:
            time.sleep(at_s)
            ok, why = paramtool.set_('anc_controller', 'algorithm', 'decnet_lms')
            out, _ = s.communicate(timeout=seconds * 3 + 120)
        finally:
            for p in (s, c):
                launcher.stop(p, 30)
        cout = c.stdout.read()
    rep = [json.loads(x) for x in out.splitlines() if x.startswith('{"nr_db"')]
    summ = [json.loads(x)['anc_controller'] for x in cout.splitlines()
            if x.startswith('{"anc_controller"')]
    if not (ok and rep and summ):
        raise RuntimeError(f'the training swap session failed: {why or out[-500:]}')
    res = {'deadline_misses': rep[-1]['deadline_misses'], 'frames': rep[-1]['frames'],
           'clock_slips': rep[-1].get('clock_slips', 0), 'algorithm': summ[-1]['algorithm'],
           'last_swap': summ[-1]['last_swap'], 'controller_peak_mb': summ[-1]['peak_rss_mb']}
    met = (res['deadline_misses'] == 0 and res['controller_peak_mb'] < 250
           and res['algorithm'] == 'decnet_lms')  # the swap landed within the session
    print(f'realtime {seconds:g} s, c_fxlms -> decnet_lms at {at_s:g} s with an empty cache '
          f'(DecNet trains meanwhile): deadline misses {res["deadline_misses"]} of '
          f'{res["frames"]} (clock slips {res["clock_slips"]}), {res["last_swap"]}, '
          f'controller peak {res["controller_peak_mb"]:.0f} MB (targets: landed, 0 misses, '
          f'< 250 MB: '
          f'{"met" if met else "NOT met"})')
    return res
