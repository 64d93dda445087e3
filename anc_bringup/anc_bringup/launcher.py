"""``anc launch``: the ANC graph as supervised processes (there is no ros2 launch here).

Writes one ROS-format parameter YAML (``anc_sim:`` / ``anc_controller:`` with
``ros__parameters``), starts the controller and then the simulator as separate processes
with ``--ros-args --params-file``, forwards extra ``--ros-args``, and shuts everything down
cleanly when the simulator finishes, on Ctrl-C or on SIGTERM. The exit code is the first
failure's (0 when both ended cleanly).
"""

from __future__ import annotations

import os
import pathlib
import signal
import subprocess
import sys
import tempfile
import time

import yaml

SIM = 'anc_sim'
CTRL = 'anc_controller'
REC = 'anc_record'
EXIT_RECORDING_LOST = 5  # the session completed, its recorder died during it


def build_params(params_file: str | None, sim: dict, ctrl: dict) -> dict:
    doc: dict = {}
    if params_file:
        try:
            doc = yaml.safe_load(pathlib.Path(params_file).read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise ValueError(f'{params_file}: not a readable parameter YAML ({exc})') from None
        if not isinstance(doc, dict):
            raise ValueError(f'{params_file}: expected a mapping of node names')
    for node, extra in ((SIM, sim), (CTRL, ctrl)):
        entry = doc.setdefault(node, {}).setdefault('ros__parameters', {})
        entry.update({k: v for k, v in extra.items() if v is not None})
    return doc


def _env() -> dict:
    env = dict(os.environ)
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    env.setdefault('PYTHONUNBUFFERED', '1')
    return env


def _stop(proc: subprocess.Popen, timeout: float = 10.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def launch(sim: dict, ctrl: dict, params_file: str | None = None,
           ros_args: list[str] | None = None, record: str | None = None,
           quiet: bool = False, record_params: dict | None = None) -> int:
    """Start the graph; with ``record`` also ``anc_record`` into that bag directory (it
    starts first, and the simulator waits for its subscriptions, so no frame is lost)."""
    if record:
        rec = pathlib.Path(record)
        if rec.exists() and (not rec.is_dir() or any(rec.iterdir())):
            raise ValueError(f'{rec} exists and is not empty: choose a new bag directory')
        sim = {**sim, 'min_subscribers': 2}
    doc = build_params(params_file, sim, ctrl)
    if record:
        doc[REC] = {'ros__parameters': {'output': str(record),
                                        'wait_for': ['/anc/drive', '/anc/metrics'],
                                        **(record_params or {})}}
    tmp = tempfile.NamedTemporaryFile('w', suffix='.yaml', prefix='anc-params-', delete=False)
    with tmp:
        yaml.safe_dump(doc, tmp)
    extra = list(ros_args or [])
    out = subprocess.DEVNULL if quiet else None
    procs = {}
    terminated = []

    def on_term(signum, frame):
        terminated.append(signum)

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        nodes = [(CTRL, 'anc_controller_node.controller_node'), (SIM, 'anc_sim_node.sim_node')]
        if record:
            nodes.insert(0, (REC, 'anc_bringup.recorder'))
        for name, module in nodes:
            procs[name] = subprocess.Popen(
                [sys.executable, '-m', module, '--ros-args', '--params-file', tmp.name,
                 *extra], env=_env(), stdout=out)
        code = 0
        rec_died = False
        while True:
            if terminated:
                code = 128 + signal.SIGTERM
                break
            if procs[SIM].poll() is not None:
                code = procs[SIM].returncode
                break
            if REC in procs and not rec_died and procs[REC].poll() is not None:
                # The session goes on without it; what reached the disk is recoverable.
                rec_died = True
                print(f'anc launch: {REC} exited with {procs[REC].returncode}; the session '
                      f'goes on unrecorded (`anc bag repair {record}` recovers what was '
                      f'written; exit {EXIT_RECORDING_LOST} at the end)', file=sys.stderr)
            if procs[CTRL].poll() is not None:
                print(f'anc launch: {CTRL} exited with {procs[CTRL].returncode}; stopping',
                      file=sys.stderr)
                code = procs[CTRL].returncode or 1
                break
            time.sleep(0.05)
    except KeyboardInterrupt:
        code = 130
    finally:
        signal.signal(signal.SIGTERM, old)
        if REC in procs and code == 0:
            time.sleep(0.5)  # the last frames in flight reach the recorder
        for name in (SIM, CTRL, REC):
            if name in procs and not (name == REC and rec_died):
                rc = _stop(procs[name])
                if code == 0 and rc not in (0, -signal.SIGINT):
                    code = rc if rc > 0 else 1
        if code == 0 and rec_died:
            code = EXIT_RECORDING_LOST
        os.unlink(tmp.name)
    return code
