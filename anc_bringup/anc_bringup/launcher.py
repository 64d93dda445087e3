"""``anc launch``: the ANC graph as supervised processes (there is no ros2 launch here).

Writes one ROS-format parameter YAML (``anc_sim:`` / ``anc_controller:`` with
``ros__parameters``), starts the controller and then the simulator as separate processes
with ``--ros-args --params-file``, forwards extra ``--ros-args``, and shuts everything down
cleanly when the simulator finishes, on Ctrl-C or on SIGTERM. The exit code is the first
failure's (0 when both ended cleanly).

Before anything starts (and before a ``--record`` bag exists), every parameter is checked
against the nodes' tables (``graphparams``): its name (a misspelled one is refused with the
nearest valid name), type, range and, for ``algorithm``, whether the graph runs it. A
``-p NAME:=VALUE`` forwarded in ``--ros-args`` goes to the node(s) that have ``NAME``
(``-p NODE:NAME:=VALUE`` to that node). A session that ends in a failure before any frame
was recorded leaves no bag behind.

``seconds`` 0 runs until stopped: Ctrl-C (SIGINT) or SIGTERM ends the session as its
normal end (the simulator's report, the bag finalized) and the exit code is 0. The nodes
run in process groups of their own, so that a terminal's Ctrl-C reaches the launcher only
and it stops them in order: the simulator first (its report), then the controller and the
recorder (the last frames in the bag); they die with the launcher however it dies.
"""

from __future__ import annotations

import os
import pathlib
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import yaml

from . import graphparams
from .params import LAUNCHER_PID, ParameterNameError, check_names, coerce, did_you_mean

SIM = graphparams.SIM_NODE
CTRL = graphparams.CONTROLLER_NODE
REC = graphparams.RECORDER_NODE
VIEW = graphparams.VIEW_NODE
EXIT_RECORDING_LOST = 5  # the session completed, its recorder died during it
EXIT_BRINGUP = 6  # a managed node refused a transition of the bring-up
LIFECYCLE = ('autostart', 'manual')
MANAGED = [CTRL]  # the managed nodes, in bring-up order
WILDCARDS = ('/**', '**')


def build_params(params_file: str | None, sim: dict, ctrl: dict) -> dict:
    doc: dict = {}
    if params_file:
        try:
            doc = yaml.safe_load(pathlib.Path(params_file).read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise ValueError(f'{params_file}: not a readable parameter YAML ({exc})') from None
        if not isinstance(doc, dict):
            raise ValueError(f'{params_file}: expected a mapping of node names')
        for node, entry in doc.items():
            if not isinstance(entry, dict) or not isinstance(
                    entry.get('ros__parameters', {}), dict):
                raise ValueError(f'{params_file}: {node}: expected ros__parameters: a mapping '
                                 f'of parameter names')
    for node, extra in ((SIM, sim), (CTRL, ctrl)):
        entry = doc.setdefault(node, {}).setdefault('ros__parameters', {})
        entry.update({k: v for k, v in extra.items() if v is not None})
    return doc


def _valid(node: str) -> set[str]:
    return set(graphparams.TABLES[node]) | set(graphparams.RCLPY_OWN)


def route_ros_args(doc: dict, ros_args: list[str], nodes: tuple[str, ...]) -> list[str]:
    """Move each ``-p NAME:=VALUE`` of ``ros_args`` into ``doc`` for the nodes among
    ``nodes`` whose table has ``NAME`` (``-p NODE:NAME:=VALUE``: for NODE), valued as YAML
    like rcl values it; rclpy's own parameters (``use_sim_time``) go to every node; the
    rest of ``ros_args`` is returned unchanged. A name no node has is refused."""
    rest, i = [], 0
    while i < len(ros_args):
        arg = ros_args[i]
        if arg in ('-p', '--param') and i + 1 < len(ros_args) and ':=' in ros_args[i + 1]:
            lhs, text = ros_args[i + 1].split(':=', 1)
            node, _, name = lhs.rpartition(':')
            value = yaml.safe_load(text) if text else ''
            if node:
                if node not in nodes:
                    raise ValueError(f'-p {ros_args[i + 1]}: no node {node!r} in the graph '
                                     f'({", ".join(nodes)})')
                targets = [node]
            else:
                targets = [n for n in nodes if name in _valid(n)]
                if not targets:
                    every = sorted(set().union(*(_valid(n) for n in nodes)))
                    raise ParameterNameError(
                        f'-p {ros_args[i + 1]}: no node of the graph has a parameter '
                        f'{name!r}{did_you_mean(name, every)}; their parameters are '
                        + '; '.join(f'{n}: {", ".join(sorted(graphparams.TABLES[n]))}'
                                    for n in nodes))
            for n in targets:
                doc.setdefault(n, {}).setdefault('ros__parameters', {})[name] = value
            i += 2
            continue
        rest.append(arg)
        i += 1
    return rest


def check(doc: dict, nodes: tuple[str, ...]):
    """Every section of ``doc`` names a node of the graph and every parameter in it one of
    that node's, of its type and range; the algorithm is one the graph runs. Raises
    ValueError naming what is wrong (nothing has started yet)."""
    for section, entry in doc.items():
        params = (entry or {}).get('ros__parameters', {}) or {}
        if section in WILDCARDS:  # every node gets these: only names every node has
            common = set.intersection(*(_valid(n) for n in nodes))
            check_names(f'{section} (every node)', params, common)
            continue
        node = str(section).lstrip('/')
        if node not in nodes:
            raise ValueError(f'parameters for {section!r}: no such node in the graph'
                             f'{did_you_mean(node, nodes)}; its nodes are {", ".join(nodes)}')
        check_names(node, params, _valid(node), graphparams.RESERVED.get(node))
        table = graphparams.TABLES[node]
        for name, value in params.items():
            if name in table:
                coerce(f'{node} {name}', value, table[name])
        if node == CTRL and 'algorithm' in params:
            graphparams.check_algorithm(coerce('algorithm', params['algorithm'],
                                               table['algorithm']))


def _env() -> dict:
    env = dict(os.environ)  # AMENT_PREFIX_PATH: see anc_bringup/__init__.py
    env.setdefault('PYTHONUNBUFFERED', '1')
    env[LAUNCHER_PID] = str(os.getpid())  # a node that starts after our death ends at once
    return env


def stop(proc: subprocess.Popen | None, timeout: float = 10.0,
         sig: int = signal.SIGINT) -> int | None:
    """End a process it started: ``sig``, then SIGKILL after ``timeout``; its exit code."""
    if proc is None:
        return None
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode



def _frames_recorded(record: pathlib.Path) -> int | None:
    """Frames of /anc/reference in the finalized bag, None if it cannot be read."""
    from . import bag, qos

    try:
        with bag.BagReader(record, verify='read') as r:
            t = r.topics.get(qos.REFERENCE)
            return t.count if t else 0
    except bag.BagError:
        return None


def launch(sim: dict, ctrl: dict, params_file: str | None = None,
           ros_args: list[str] | None = None, record: str | None = None,
           quiet: bool = False, record_params: dict | None = None,
           view: dict | None = None, lifecycle: str = 'autostart') -> int:
    """Start the graph; with ``record`` also ``anc_record`` into that bag directory (it
    starts first, and the simulator waits for its subscriptions, so no frame is lost); with
    ``view`` (its parameters) also ``anc_view``, before the others and stopped after them
    (the simulator waits for it too; with ``record`` it republishes its derived values and
    the recorder writes them).

    ``lifecycle``: 'autostart' = the launcher's lifecycle manager configures and then
    activates the managed nodes (the controller) in order, and deactivates them in reverse
    once the simulator has stopped; a failed transition stops the launch (exit
    EXIT_BRINGUP) with which node and why. 'manual' = they are left unconfigured (``anc
    lifecycle set anc_controller configure``, then ``activate``)."""
    from . import qos

    nodes = (SIM, CTRL) + ((REC,) if record else ()) + ((VIEW,) if view is not None else ())
    doc = build_params(params_file, sim, ctrl)
    extra = route_ros_args(doc, list(ros_args or []), nodes)
    if view is not None:
        vp = doc.setdefault(VIEW, {}).setdefault('ros__parameters', {})
        vp.update({k: v for k, v in view.items() if v is not None})
        if record:
            vp['republish'] = True
            doc.setdefault(REC, {}).setdefault('ros__parameters', {}).setdefault(
                'topics', [*graphparams.RECORDER['topics'][0], *qos.VIEW_DERIVED])
    if record:
        # with the view, the recorder also waits for its derived topics' publishers (the
        # simulator waits for the recorder's frame subscriptions, made only after those)
        first = ['/anc/drive', '/anc/metrics'] + ([qos.VIEW_DERIVED[0]] if view is not None
                                                  else [])
        doc.setdefault(REC, {}).setdefault('ros__parameters', {}).update(
            {'output': str(record), 'wait_for': first, **(record_params or {})})
    if record:  # the simulator waits for their subscriptions
        doc[SIM]['ros__parameters']['min_subscribers'] = 2
    if view is not None:
        doc[SIM]['ros__parameters']['monitors'] = 1
    if lifecycle not in LIFECYCLE:
        raise ValueError(f'--lifecycle {lifecycle!r}: one of {", ".join(LIFECYCLE)}')
    doc[CTRL]['ros__parameters']['autostart'] = False  # the manager (or the user) brings it up
    check(doc, nodes)
    rec = made = None
    if record:
        from . import bag

        rec = bag.check_new_bag(record)  # refused before anything starts
        made = not rec.exists()
    until_stopped = float(doc[SIM]['ros__parameters'].get('seconds', 60.0)) == 0
    tmp = tempfile.NamedTemporaryFile('w', suffix='.yaml', prefix='anc-params-', delete=False)
    with tmp:
        yaml.safe_dump(doc, tmp)
    out = subprocess.DEVNULL if quiet else None
    procs = {}
    stopped = []  # the signal that asked the launcher to stop

    def on_term(signum, frame):
        stopped.append(signum)

    old = signal.signal(signal.SIGTERM, on_term)
    code = 0
    manager = None
    rec_died = False
    try:
        order = [(CTRL, 'anc_controller_node.controller_node'), (SIM, 'anc_sim_node.sim_node')]
        if record:
            order.insert(0, (REC, 'anc_bringup.recorder'))
        if view is not None:
            order.insert(0, (VIEW, 'anc_bringup.view'))
        if lifecycle == 'autostart':  # (its DDS participant first: the nodes find it as
            manager = _manager(MANAGED)  # they start, and it finds them)
        for name, module in order:
            procs[name] = subprocess.Popen(
                [sys.executable, '-m', module, '--ros-args', '--params-file', tmp.name,
                 *extra], env=_env(), stdout=out, process_group=0)
        if manager is not None:
            up = manager.bring_up(lambda: not stopped and all(
                p.poll() is None for n, p in procs.items() if n in (SIM, CTRL)))
            ended = [n for n in (SIM, CTRL) if procs[n].poll() is not None]
            if ended:  # a node that ended during the bring-up: its own exit says why
                code = procs[ended[0]].returncode or 1
                print(f'anc launch: {ended[0]} exited with {procs[ended[0]].returncode}; '
                      f'stopping', file=sys.stderr)
            elif not up.ok and not stopped:
                print(f'anc launch: bring-up failed: {up.why()}; stopping', file=sys.stderr)
                code = EXIT_BRINGUP
        else:
            print(f'anc launch: --lifecycle manual: {", ".join(MANAGED)} left unconfigured; '
                  f'`anc lifecycle set NODE configure`, then `activate`', file=sys.stderr)
        while code == 0:
            if stopped:
                break
            if procs[SIM].poll() is not None:
                code = procs[SIM].returncode
                break
            if VIEW in procs and procs[VIEW].poll() is not None and procs[VIEW].returncode:
                print(f'anc launch: {VIEW} exited with {procs[VIEW].returncode}; stopping',
                      file=sys.stderr)
                code = procs[VIEW].returncode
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
        stopped.append(signal.SIGINT)
    finally:
        signal.signal(signal.SIGTERM, old)
        if stopped:
            # The simulator ends the session at its next frame with its report; for an
            # open-ended session (seconds 0) that is its normal end.
            rc = stop(procs[SIM]) if SIM in procs else 0
            code = rc if until_stopped and rc not in (0, -signal.SIGINT) else \
                0 if until_stopped else 128 + stopped[0]
        if manager is not None:
            if code == 0:  # in reverse order, each fades to silence
                manager.take_down()
            manager.close()
        if REC in procs and code == 0:
            time.sleep(0.5)  # the last frames in flight reach the recorder
        for name in (SIM, CTRL, VIEW, REC):  # the recorder last: it gets what they sent
            if name in procs and not (name == REC and rec_died):
                # after a failure, SIGTERM: a node still importing (its handlers not yet
                # installed) ends quietly, where SIGINT would print a KeyboardInterrupt
                rc = stop(procs[name], sig=signal.SIGTERM if code else signal.SIGINT)
                if code == 0 and rc not in (0, -signal.SIGINT):
                    code = rc if rc > 0 else 1
        if code == 0 and rec_died:
            code = EXIT_RECORDING_LOST
        os.unlink(tmp.name)
        if rec is not None and code != 0 and made and rec.exists() \
                and _frames_recorded(rec) == 0:
            shutil.rmtree(rec, ignore_errors=True)  # a failed start: no empty bag left
            print(f'anc launch: no frame was recorded; {rec} removed', file=sys.stderr)
    return code


def _manager(nodes):
    from .lifecycle import Manager

    return Manager(nodes)
