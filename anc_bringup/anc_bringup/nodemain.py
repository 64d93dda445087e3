"""The ``main`` of the nodes (controller, recorder, replay): init, run, report one JSON
line on stdout, and shut down cleanly on Ctrl-C, SIGTERM (also when their parent, a
launcher, dies) or a clear error (on stderr, exit code 2). The simulator has a main of its
own: a signal ends its session at the next frame, with its report and save file."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException

from .params import exit_with_parent


def run(name: str, make: Callable, body: Callable, report: Callable, close: Callable,
        errors: tuple = (ValueError,), args=None) -> int:
    exit_with_parent()  # a launcher that dies takes the node with it (SIGTERM: a clean end)
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = make()
        body(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except errors as exc:
        print(f'{name}: {exc}', file=sys.stderr)
        code = 2
    finally:
        if node is not None:
            close(node)
            print(json.dumps({name: report(node)}), flush=True)
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code


def spin(node):
    """Spin ``node`` with the events executor until shutdown."""
    from rclpy.experimental import EventsExecutor

    ex = EventsExecutor()
    ex.add_node(node)
    while rclpy.ok():
        ex.spin_once(timeout_sec=0.1)
