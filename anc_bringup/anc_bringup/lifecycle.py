"""Managed nodes on rclpy: our guard around its change_state service, transition callbacks
that say why they fail, and a client of a managed node's services (the launcher's manager,
``anc lifecycle``). The plans (order, abort) are :mod:`anc_core.lifecycle`.

rclpy's own ``change_state`` service raises out of the executor on a transition *id* that is
not valid from the node's state (ros2/rclpy#1209, Jazzy): :func:`guard` answers it, and an
unknown *label*, with ``success=False`` and a logged reason; the node and its state stay.
"""

from __future__ import annotations

import functools
import os
import time

from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions, GetState
from rclpy.lifecycle import TransitionCallbackReturn

from anc_core.lifecycle import LifecycleError, check


def state_of(node) -> str:
    """The managed node's primary state label (unconfigured, inactive, active, finalized)."""
    return node._state_machine.current_state[1]


def guard(node):
    """Route ``node``'s change_state service through a check of the request against the
    transitions valid from its state (by id or by label)."""
    base = node._service_change_state.callback
    node.transition_refused = ''

    def on_change_state(req, resp):
        valid = {int(t[0]): t[1] for t in node._state_machine.available_transitions}
        label, tid = req.transition.label, int(req.transition.id)
        if label:
            ok = label in valid.values()
        else:
            ok = tid in valid
        if not ok:
            st = state_of(node)
            what = repr(label) if label else f'id {tid}'
            why = (f'transition {what} refused: not valid from {st}; valid there: '
                   + (', '.join(f'{lb} (id {i})' for i, lb in sorted(valid.items()))
                      or 'none'))
            node.transition_refused = why
            node.get_logger().warn(why)
            resp.success = False
            return resp
        return base(req, resp)

    node._service_change_state.callback = on_change_state


def transition(fn):
    """A transition callback ``fn(self, state) -> str`` ('' = success, else why it failed:
    the node stays in its state). An exception is logged with its reason and is a failure
    (rclpy would swallow it)."""
    @functools.wraps(fn)
    def run(self, state):
        try:
            why = fn(self, state)
        except Exception as exc:  # noqa: BLE001  (a transition fails; the node goes on)
            why = f'{type(exc).__name__}: {exc}'
        name = fn.__name__.removeprefix('on_')
        if why:
            self.transition_refused = f'{name} failed: {why}'
            self.get_logger().error(self.transition_refused)
            return TransitionCallbackReturn.FAILURE
        self.get_logger().info(f'{name}: now {_goal(name)}')
        return TransitionCallbackReturn.SUCCESS
    return run


def _goal(name: str) -> str:
    return {'configure': 'inactive', 'activate': 'active', 'deactivate': 'inactive',
            'cleanup': 'unconfigured', 'shutdown': 'finalized'}.get(name, name)


class Client:
    """The services of managed nodes, from a node of ours: ``get``, ``set`` by label (as
    ``ros2 lifecycle set`` does), ``transitions``."""

    def __init__(self, node, spin):
        self.node, self.spin = node, spin  # spin(timeout_s): run the caller's executor
        self.clients: dict = {}

    def _client(self, target: str, srv, name: str):
        key = (target, name)
        if key not in self.clients:
            self.clients[key] = self.node.create_client(srv, f'/{target}/{name}')
        return self.clients[key]

    def _call(self, target: str, srv, name: str, req, timeout_s: float):
        cl = self._client(target, srv, name)
        t_end = time.monotonic() + timeout_s
        while not cl.service_is_ready():
            if time.monotonic() >= t_end:
                raise LifecycleError(f'{target}: no {name} service (is it a managed node, '
                                     f'and running?)')
            self.spin(0.05)
        fut = cl.call_async(req)
        while not fut.done():
            if time.monotonic() >= t_end:
                raise LifecycleError(f'{target}: {name} did not answer in {timeout_s:g} s')
            self.spin(0.05)
        return fut.result()

    def get(self, target: str, timeout_s: float = 5.0) -> str:
        return self._call(target, GetState, 'get_state', GetState.Request(),
                          timeout_s).current_state.label

    def transitions(self, target: str, timeout_s: float = 5.0) -> list[tuple[str, int, str]]:
        """[(label, id, goal state)] valid from the node's state."""
        r = self._call(target, GetAvailableTransitions, 'get_available_transitions',
                       GetAvailableTransitions.Request(), timeout_s)
        return [(t.transition.label, int(t.transition.id), t.goal_state.label)
                for t in r.available_transitions]

    def set(self, target: str, label: str, timeout_s: float = 30.0) -> tuple[bool, str]:
        """(success, why): a transition the node's state does not allow is refused here,
        with what it allows, before any request."""
        try:
            check(self.get(target, min(timeout_s, 5.0)), label)
        except LifecycleError as exc:
            return False, str(exc)
        req = ChangeState.Request(transition=Transition(label=label))
        ok = bool(self._call(target, ChangeState, 'change_state', req, timeout_s).success)
        return ok, '' if ok else 'the node refused it (its log and /diagnostics say why)'


def with_client(fn):
    """``fn(Client)`` on a node of its own (a command line: ``anc lifecycle``)."""
    import rclpy

    rclpy.init()
    node = rclpy.create_node(f'anc_lifecycle_{os.getpid()}')
    try:
        return fn(Client(node, lambda t: rclpy.spin_once(node, timeout_sec=t)))
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
