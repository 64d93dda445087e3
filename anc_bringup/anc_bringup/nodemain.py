"""The ``main`` of every node (simulator, controller, recorder, replay): init, run, report
one JSON line on stdout, and shut down cleanly on Ctrl-C, SIGTERM (also when their parent,
a launcher, dies) or a clear error (on stderr, exit code 2)."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable

import rclpy
from rclpy._rclpy_pybind11 import RCLError
from rclpy.executors import ExternalShutdownException
from rclpy.signals import SignalHandlerOptions

from .params import exit_with_parent, stop_on_signals


def run(name: str, make: Callable, body: Callable, report: Callable | None,
        close: Callable, errors: tuple = (ValueError,), args=None,
        graceful: Callable | None = None, interrupted: Callable | None = None) -> int:
    """``make()`` the node, ``body(node)`` (its exit code, or None for 0), then ``close`` it
    and print ``{name: report(node)}`` (no line with ``report`` None).

    ``graceful(node)``: the node's ``threading.Event`` that a first SIGINT or SIGTERM sets
    (the node ends its work at the next frame, with its report and files); a second one
    interrupts it, and ``interrupted(node)`` keeps what it can. Without it, rclpy's own
    handler interrupts at once."""
    exit_with_parent()  # a launcher that dies takes the node with it (SIGTERM: a clean end)
    # One BLAS thread: a node's work is its frames, and OpenBLAS's idle workers spin on the
    # core its peers (the simulator, the controller, jackd) need (see anc_core.estimator;
    # numpy's now, scipy's where the identification loads it: not imported here for that)
    from anc_core.estimator import one_blas_thread

    one_blas_thread(scipy_too=False)
    try:
        if graceful is None:
            rclpy.init(args=args)
        else:  # rclpy's handler would shut the context down under a publish in progress
            rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except RCLError as exc:  # a malformed -p or params file: rcl's own words
        print(f'{name}: error: {exc}', file=sys.stderr, flush=True)
        return 2
    node = None
    code = 0
    try:
        node = make()
        if graceful is not None:
            stop_on_signals(graceful(node))
        code = body(node) or 0
    except (KeyboardInterrupt, ExternalShutdownException):
        if node is not None and interrupted is not None:
            interrupted(node)
    except RCLError:
        if rclpy.ok():
            raise
        # A signal shut the context down while the node was being built (a launcher
        # stopping it at start-up): rcl refuses the rest, which is an interrupt too.
        if node is not None and interrupted is not None:
            interrupted(node)
    except errors as exc:
        print(f'{name}: error: {exc}', file=sys.stderr, flush=True)
        code = 2
    finally:
        if node is not None:
            close(node)
            if report is not None:
                print(json.dumps({name: report(node)}), flush=True)
            node.destroy_node()
        rclpy.try_shutdown()
    return code


def spin(node, stop=None):
    """Spin ``node`` with the events executor until shutdown (or ``stop``, a
    ``threading.Event``, is set); returns the executor."""
    from rclpy.experimental import EventsExecutor

    ex = EventsExecutor()
    ex.add_node(node)
    while rclpy.ok() and not (stop is not None and stop.is_set()):
        ex.spin_once(timeout_sec=0.1)
    return ex
