"""Helpers for graph tests: nodes as processes on the session's isolated DDS domain."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time

import yaml

from anc_bringup import launcher

SIM = 'anc_sim_node.sim_node'
CTRL = 'anc_controller_node.controller_node'


def env() -> dict:
    e = dict(os.environ)
    e.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    e['PYTHONUNBUFFERED'] = '1'
    return e


def start(module: str, node: str, params: dict, cmd: list[str] | None = None,
          cwd=None):
    f = tempfile.NamedTemporaryFile('w', suffix='.yaml', delete=False)
    with f:
        yaml.safe_dump({node: {'ros__parameters': params}}, f)
    argv = cmd or [sys.executable, '-m', module]
    return subprocess.Popen(argv + ['--ros-args', '--params-file', f.name], env=env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=cwd)


def stop(proc: subprocess.Popen, timeout: float = 15.0) -> str:
    """SIGINT, then SIGKILL; always reaps the process. Returns its output."""
    launcher.stop(proc, timeout)
    return proc.stdout.read() if proc.stdout else ''


def json_lines(text: str, key: str | None = None) -> list[dict]:
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line.startswith('{'):
            with contextlib.suppress(json.JSONDecodeError):
                d = json.loads(line)
                if key is None or key in d:
                    out.append(d)
    return out


@contextlib.contextmanager
def graph(sim_params: dict, ctrl_params: dict, sim_cmd=None, ctrl_cmd=None, sim_cwd=None):
    procs = []
    try:
        procs.append(start(CTRL, 'anc_controller', ctrl_params, ctrl_cmd))
        procs.append(start(SIM, 'anc_sim', sim_params, sim_cmd, cwd=sim_cwd))
        yield procs[0], procs[1]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()


def wait_for_frames(count: int, timeout: float, topic: str | None = None) -> bool:
    """Wait until ``count`` more frames are seen: the controller's metrics frames, or with
    ``topic`` the simulator's reference frames (cold numba caches can take a while on first
    use)."""
    import rclpy
    from sensor_msgs.msg import Image
    from std_msgs.msg import Float32MultiArray

    from anc_bringup import qos

    rclpy.init()
    node = rclpy.create_node('frame_counter')
    seen = []
    if topic is None:
        node.create_subscription(Float32MultiArray, qos.METRICS, seen.append, qos.STATUS)
    else:
        node.create_subscription(Image, topic, seen.append, qos.FRAMES)
    try:
        t_end = time.monotonic() + timeout
        while len(seen) < count and time.monotonic() < t_end:
            rclpy.spin_once(node, timeout_sec=0.1)
        return len(seen) >= count
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def wait_for_node(name: str, timeout: float) -> bool:
    """Wait until a node named ``name`` is in the graph (discovered)."""
    import rclpy

    rclpy.init()
    node = rclpy.create_node('node_watch')
    try:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if name in node.get_node_names():
                return True
            rclpy.spin_once(node, timeout_sec=0.2)
        return False
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
