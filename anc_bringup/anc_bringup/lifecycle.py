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
import sys
import time
from collections.abc import Callable

from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions, GetState
from rclpy.lifecycle import TransitionCallbackReturn

from anc_core.lifecycle import TRANSITIONS, LifecycleError, check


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
    (rclpy would swallow it). The outcome is logged and published as a ``<node>:
    lifecycle`` diagnostics status (ERROR with the reason when it failed), where a manager
    reads why."""
    @functools.wraps(fn)
    def run(self, state):
        try:
            why = fn(self, state)
        except Exception as exc:  # noqa: BLE001  (a transition fails; the node goes on)
            why = f'{type(exc).__name__}: {exc}'
        name = fn.__name__.removeprefix('on_')
        # (state: the one it left; the goal as the managed-node design has it)
        to = state.label if why else TRANSITIONS.get(state.label, {}).get(name, name)
        text = f'{name} failed: {why}' if why else f'{name}: now {to}'
        if why:
            self.transition_refused = text
            self.get_logger().error(text)
        else:
            self.get_logger().info(text)
        pub = getattr(self, 'pub_diag', None)
        if pub is not None:
            from . import diag
            pub.publish(diag.array(diag.status(
                diag.name(self.get_name(), 'lifecycle'), text,
                {'transition': name, 'state': to,
                 'reason': why}, diag.ERROR if why else diag.OK)))
        return TransitionCallbackReturn.FAILURE if why else TransitionCallbackReturn.SUCCESS
    return run


class ManagedHost:
    """The life cycle of a node around an :class:`anc_core.host.ControllerHost` (mixed into
    a ``LifecycleNode``; the node has ``host``, ``autostart``, ``pump()`` and
    ``make_host(params)``): unconfigured, no session; ``configure`` starts the session
    announced on /anc/config muted (``start_session``), or fails with why and stays
    unconfigured; ``activate`` / ``deactivate`` fade the drives in / to silence (the weights
    held); ``cleanup`` releases the controller; ``shutdown`` and errors mute at once. With
    ``autostart`` the node configures and activates itself on /anc/config (an autostart
    that cannot configure sets ``failed``: the node exits with it)."""

    announced: str | None = None  # the latest /anc/config
    failed = ''

    def fresh_host(self, p=None):
        """A host without a session (at start, and after a cleanup or a failed configure),
        muted until activated; ``p``: its parameters (default: the current host's).
        ``make_host`` may give None (a node without a controller: the audio node in split
        mode)."""
        old = getattr(self, 'host', None)
        if old is not None:
            p = p or old.p
            old.close()
        self.host = self.make_host(p)
        if self.host is not None:
            self.host.active = False
        if getattr(self, 'params', None) is not None:
            self.params.host = self.host

    def gate(self, on: bool, fade: bool = True):
        """The drives on (faded in) or off (faded to silence, or at once)."""
        self.host.set_active(on, fade)

    def on_config(self, msg):
        self.announced = msg.data
        if self.host.session is not None:  # a repeat, or a new one (logged: restart)
            self.start_session()
        elif self.autostart and state_of(self) == 'unconfigured':
            self.bring_up_self()

    def bring_up_self(self) -> str:
        """``autostart``: configure, then activate; '' or why it could not (``failed``)."""
        self.trigger_configure()
        if state_of(self) == 'inactive':
            self.trigger_activate()
        else:
            self.failed = self.transition_refused or 'configure failed'
        return self.failed

    def start_session(self) -> str:
        """The announced session started on the host: '' or why it cannot run."""
        from anc_core.session import SessionConfig

        if self.announced is None:
            return 'no session: nothing on /anc/config yet (start the simulator or the ' \
                   'audio node first)'
        try:
            started = self.host.start(SessionConfig.from_json(self.announced))
        except (ValueError, KeyError, TypeError) as exc:
            self.host.refuse(f'bad /anc/config: {exc}')
            return self.host.state
        return self.host.fatal if started else ''

    @transition
    def on_configure(self, state) -> str:
        why = self.start_session()
        if why:
            self.fresh_host()
        return why

    @transition
    def on_activate(self, state) -> str:
        self.gate(True)
        return ''

    @transition
    def on_deactivate(self, state) -> str:
        self.gate(False)  # faded to silence over fade_frames; the weights held
        return ''

    @transition
    def on_cleanup(self, state) -> str:
        self.fresh_host()
        return ''

    @transition
    def on_shutdown(self, state) -> str:
        self.mute()
        return ''

    def on_error(self, state):
        self.mute()
        self.fresh_host()
        return TransitionCallbackReturn.SUCCESS  # -> unconfigured, muted

    def mute(self):
        """Silence from the next drive on, at once (shutdown, an error, a signal)."""
        import rclpy

        self.gate(False, fade=False)
        if rclpy.ok() and hasattr(self, 'pump'):  # the silence out now (after a signal the
            self.pump()  # context is gone: nothing can be sent)


class Client:
    """The services of managed nodes, from a node of ours: ``get``, ``set`` by label (as
    ``ros2 lifecycle set`` does), ``transitions``."""

    def __init__(self, node, spin):
        self.node, self.spin = node, spin  # spin(timeout_s): run the caller's executor
        self.clients: dict = {}

    def prepare(self, target: str):
        """Make the clients of ``target``'s services now (discovery takes a moment)."""
        for srv, name in ((GetState, 'get_state'), (ChangeState, 'change_state'),
                          (GetAvailableTransitions, 'get_available_transitions')):
            self._client(target, srv, name)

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


CONFIGURE_TRIES = 5


class Manager:
    """A lifecycle manager for ``anc launch``: on a node of its own in the launcher's
    process, it brings the managed nodes up in order (:func:`anc_core.lifecycle.bring_up`)
    and takes them down in reverse (:func:`anc_core.lifecycle.take_down`).

    A controller configures on the session the simulator announces: the manager waits for
    /anc/config and ``settle_s`` more before a configure, and asks again (``CONFIGURE_TRIES``
    in all, ``settle_s`` later each time) in case the controller has not had it yet."""

    def __init__(self, nodes: list[str], settle_s: float = 0.1):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.signals import SignalHandlerOptions
        from std_msgs.msg import String

        from . import qos
        from .loopenv import discovery

        self.rclpy = rclpy
        discovery()  # (before its participant exists)
        if not rclpy.ok():
            rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(f'anc_lifecycle_manager_{os.getpid()}')
        self.client = Client(self.node, self.spin)
        self.nodes, self.settle_s = list(nodes), float(settle_s)
        self.states: dict[str, str] = {}
        self.config_at: float | None = None
        self.node.create_subscription(String, qos.CONFIG, self._config, qos.CONFIG_QOS)
        self.node.create_subscription(DiagnosticArray, qos.DIAGNOSTICS, self._diag, qos.STATUS)
        self.refusals: dict[str, str] = {}  # node -> the reason of its last failed transition
        self.alive: Callable[[], bool] = lambda: True
        for n in self.nodes:  # discovered while the nodes start, not one after the other
            self.client.prepare(n)

    def _diag(self, msg):
        for st in msg.status:
            node, _, task = st.name.partition(': ')
            if task == 'lifecycle' and st.level == st.ERROR:
                kv = {v.key: v.value for v in st.values}
                self.refusals[node] = kv.get('reason') or st.message

    def _config(self, msg):
        if self.config_at is None:
            self.config_at = time.monotonic()

    def spin(self, timeout_s: float):
        if not self.alive():
            raise LifecycleError('a node of the graph ended during the bring-up')
        self.rclpy.spin_once(self.node, timeout_sec=timeout_s)

    def change(self, node: str, label: str) -> tuple[bool, str]:
        tries = CONFIGURE_TRIES if label == 'configure' else 1
        for i in range(tries):
            if label == 'configure':  # (the controller's /anc/config comes with the manager's)
                while time.monotonic() < self.config_at + self.settle_s * (i + 1):
                    self.spin(0.05)
            self.refusals.pop(node, None)
            ok, why = self.client.set(node, label)
            if ok:
                break
        if not ok:  # the node's own reason, from its lifecycle status
            t_end = time.monotonic() + 1.0
            while node not in self.refusals and time.monotonic() < t_end:
                self.spin(0.05)
            why = self.refusals.get(node, why)
        return ok, why

    def bring_up(self, alive: Callable[[], bool], timeout_s: float = 60.0):
        """Every node configured, then activated; the outcome (``ok``, ``why()``)."""
        from anc_core.lifecycle import Outcome, bring_up

        self.alive = alive
        t_end = time.monotonic() + timeout_s
        try:
            for n in self.nodes:
                self.states[n] = self.client.get(n, timeout_s)
            while self.config_at is None:
                if time.monotonic() >= t_end:
                    return Outcome(failed=(self.nodes[0], 'configure',
                                           f'no /anc/config within {timeout_s:g} s'))
                self.spin(0.1)
            return bring_up(self.nodes, self.change, self.states)
        except LifecycleError as exc:
            return Outcome(failed=(self.nodes[0], 'bring-up', str(exc)))

    def take_down(self, cleanup: bool = False):
        """Deactivate (each fades to silence), in reverse order; errors are reported, not
        raised (the processes are stopped next)."""
        from anc_core.lifecycle import take_down

        self.alive = lambda: True
        try:
            return take_down(self.nodes, self.change, self.states, cleanup=cleanup)
        except LifecycleError as exc:
            print(f'anc launch: take-down: {exc}', file=sys.stderr)
            return None

    def close(self):
        self.node.destroy_node()
        self.rclpy.try_shutdown()
