"""``anc launch --io jack``: the control loop on JACK, with the JACK plant as the plant.

Starts a JACK server on the dummy backend when asked (``--jack-server dummy``; a server of
its own name, beside any other), the JACK plant (``anc_jack_plant``), then the audio node
(``anc_audio``) connected to the plant's ports; runs the session; stops the plant for its
report; prints NR per mic (the plant's truth), xruns, late drives and the loop latency, and
one JSON line ``{"nr_db": ..., "xruns": ..., "late_drives": ...,
"loop_latency_samples": ...}``; stops what it started, by pid.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading

from anc_bringup.launcher import stop
from anc_core import pathsets

from . import jackio


def _exe(name: str) -> str:
    here = os.path.join(os.path.dirname(sys.executable), name)
    return here if os.path.exists(here) else (shutil.which(name) or name)


def _json_line(text: str, key: str) -> dict | None:
    for line in reversed(text.splitlines()):
        if line.startswith('{') and key in line:
            try:
                return json.loads(line)[key]
            except (ValueError, KeyError):
                pass
    return None


def _ros_params(prm: dict) -> list[str]:
    out = []
    for k, v in prm.items():
        if v is not None:
            out += ['-p', f'{k}:={json.dumps(v) if isinstance(v, str) else v}']
    return out


def _stop(proc, timeout: float = 15.0):
    return stop(proc, timeout, signal.SIGTERM)


def _bring_up(nodes: list[str], procs: list, manual: bool) -> str:
    """The managed nodes configured, then activated, in order (anc_bringup.lifecycle);
    '' or why not. ``manual``: left unconfigured for ``anc lifecycle set``."""
    from anc_bringup.lifecycle import Manager

    if manual:
        print(f'anc launch: --lifecycle manual: {", ".join(nodes)} left unconfigured; '
              f'`anc lifecycle set NODE configure`, then `activate`', file=sys.stderr)
        return ''
    m = Manager(nodes)
    try:
        up = m.bring_up(lambda: all(p.poll() is None for p in procs))
        return '' if up.ok or any(p.poll() is not None for p in procs) else up.why()
    finally:
        m.close()


def launch(a) -> int:
    """``a``: the parsed ``anc launch`` arguments (paths, noise, seconds, algorithm,
    secondary_change, identify_seconds, aux_db, jack_server, period, rate, frame_size,
    ros_args)."""
    ps = pathsets.resolve(a.paths or 'room')
    seconds = 60.0 if a.seconds is None else float(a.seconds)
    server_proc, plant, node, ctrl = None, None, None, None
    split = bool(getattr(a, 'split', False))
    server = ''
    try:
        if a.jack_server == 'dummy':
            server = f'anc-{os.getpid()}'
            server_proc = jackio.start_dummy(server, a.rate, a.period)
        elif a.jack_server:
            server = a.jack_server
        if not jackio.running(server):
            raise jackio.JackError(f'no JACK server {server or "(default)"!r} is running: '
                                   f'start one, or pass --jack-server dummy')
        plant = subprocess.Popen(
            [_exe('anc_jack_plant'), '--server', server, '--paths', a.paths or 'room',
             '--noise', a.noise or 'white', '--seconds', '0',
             '--secondary-change', a.secondary_change or '',
             '--loudspeaker', getattr(a, 'loudspeaker', None) or ''],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            stdin=subprocess.DEVNULL)
        ready = plant.stdout.readline()
        if 'anc_jack_plant_ready' not in ready:
            plant.wait(10)
            raise jackio.JackError(f'the JACK plant did not start: {plant.stderr.read()[-800:]}')
        out_plant: list[str] = []
        reader = threading.Thread(target=lambda: out_plant.append(plant.stdout.read()),
                                  daemon=True)
        reader.start()
        cap = [f'anc_jack_plant:ref_{r + 1}' for r in range(ps.R)] + \
            [f'anc_jack_plant:mic_{k + 1}' for k in range(ps.K)]
        play = [f'anc_jack_plant:spk_{k + 1}' for k in range(ps.K)]
        prm = {'server': server, 'K': ps.K, 'R': ps.R, 'fs': ps.fs, 'seconds': seconds,
               'frame_size': a.frame_size}
        cprm = {'algorithm': a.algorithm, 'identify_seconds': a.identify_seconds,
                'aux_db': a.aux_db}
        manual = getattr(a, 'lifecycle', 'autostart') == 'manual'
        prm['autostart'] = cprm['autostart'] = False  # the manager (or the user) brings them up
        if split:  # the controller node computes the drives; it identifies its paths
            prm['mode'] = 'split'
            ctrl = subprocess.Popen(
                [_exe('anc_controller'), '--ros-args',
                 *_ros_params({**cprm, 'secondary_model': 'identify'})],
                stdout=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
            cprm.pop('autostart')
        else:
            prm.update(cprm)
        args = [_exe('anc_audio'), '--ros-args', *_ros_params(prm)]
        args += ['-p', f'capture_from:={json.dumps(cap)}',
                 '-p', f'playback_to:={json.dumps(play)}']
        args += [x for x in (a.ros_args or []) if x != '--ros-args']
        node = subprocess.Popen(args, stdout=subprocess.PIPE, text=True,
                                stdin=subprocess.DEVNULL)
        managed = ['anc_audio'] + (['anc_controller'] if split else [])
        why = _bring_up(managed, [p for p in (node, ctrl) if p is not None], manual)
        if why:
            node.send_signal(signal.SIGTERM)
        try:
            out_node, _ = node.communicate()
        except KeyboardInterrupt:
            node.send_signal(signal.SIGTERM)
            out_node, _ = node.communicate()
        out_ctrl = ''
        if ctrl is not None:
            _stop(ctrl)
            out_ctrl = ctrl.stdout.read()
        _stop(plant)
        reader.join(10)
        rep_plant = _json_line(''.join(out_plant), 'anc_jack_plant') or {}
        rep_node = _json_line(out_node, 'anc_audio') or {}
        sys.stdout.write(''.join(line + '\n' for line in out_node.splitlines()
                                 if line.startswith('{"anc_audio"')))
        if why:
            print(f'anc launch: bring-up failed: {why}', file=sys.stderr)
            return 6
        if node.returncode:
            print(f'anc: error: the audio node ended with exit code {node.returncode}',
                  file=sys.stderr)
            return node.returncode
        nr = rep_plant.get('nr_db')
        win = rep_plant.get('nr_window_s')
        if nr:
            print('NR per mic (the plant): ' + ', '.join(f'mic {k + 1} {v:.2f} dB'
                                                          for k, v in enumerate(nr))
                  + (f' over {win[0]:.2f}-{win[1]:.2f} s (the last 10 % of the span the '
                     f'loudspeakers played)' if win else ''), file=sys.stderr)
        if split:
            rep_ctrl = _json_line(out_ctrl or '', 'anc_controller') or {}
            rep_node['algorithm'] = rep_ctrl.get('algorithm')
            print(f"split: missed drives {rep_node.get('missed_drives')}, rejected "
                  f"{rep_node.get('rejected_drives')}; the controller: "
                  f"{rep_ctrl.get('algorithm')}", file=sys.stderr)
        print(f"xruns {rep_node.get('xruns')} (the plant saw {rep_plant.get('xruns')}), late "
              f"drives {rep_node.get('late_drives')}, loop latency "
              f"{rep_node.get('loop_latency_samples')} samples at {ps.fs} Hz "
              f"({rep_node.get('latency_budget')})", file=sys.stderr)
        print(json.dumps({'nr_db': nr, 'xruns': rep_node.get('xruns'),
                          'plant_xruns': rep_plant.get('xruns'),
                          'late_drives': rep_node.get('late_drives'),
                          'cycles': rep_node.get('cycles'),
                          'loop_latency_samples': rep_node.get('loop_latency_samples'),
                          'latency_budget': rep_node.get('latency_budget'),
                          'identified_onset': rep_node.get('identified_onset'),
                          'secondary_onset': rep_plant.get('secondary_onset'),
                          'plant_latency': rep_plant.get('latency_samples'),
                          'nr_window_s': win,
                          'nr_db_by_second': rep_plant.get('nr_db_by_second'),
                          'period': rep_node.get('period'), 'rate': rep_node.get('rate'),
                          'algorithm': rep_node.get('algorithm'),
                          'cycle_ms_mean': rep_node.get('cycle_ms_mean'),
                          'cycle_ms_max': rep_node.get('cycle_ms_max'),
                          'compute_ms_mean': rep_node.get('compute_ms_mean'),
                          'compute_ms_max': rep_node.get('compute_ms_max'),
                          'mode': 'split' if split else 'local',
                          'missed_drives': rep_node.get('missed_drives'),
                          'rejected_drives': rep_node.get('rejected_drives')}), flush=True)
        return 0
    except (jackio.JackError, ValueError, OSError) as exc:
        print(f'anc: error: {exc}', file=sys.stderr)
        return 2
    finally:
        _stop(node)
        _stop(ctrl)
        _stop(plant)
        jackio.stop(server_proc)
