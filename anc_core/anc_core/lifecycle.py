"""Managed nodes: the ROS 2 node life cycle as the controller and its manager use it.

The states and transitions of the ROS 2 managed-node design (``lifecycle_msgs``), which
transition is valid from which state, and the bring-up and take-down orders of a lifecycle
manager: configure every node in order, then activate them in order; on a failed
transition stop, take down what was brought up (muted first), and say which node and why;
take down in reverse order (deactivate every active node, then clean up). Plain Python:
the ROS side (``anc_bringup.lifecycle``) calls the services these plans name.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

# state -> {transition label: the state it leads to} (the primary states only; the
# transition states, 'configuring' and the like, last as long as a callback)
TRANSITIONS: dict[str, dict[str, str]] = {
    'unconfigured': {'configure': 'inactive', 'shutdown': 'finalized'},
    'inactive': {'activate': 'active', 'cleanup': 'unconfigured', 'shutdown': 'finalized'},
    'active': {'deactivate': 'inactive', 'shutdown': 'finalized'},
    'finalized': {},
}
STATES = tuple(TRANSITIONS)
LABELS = ('configure', 'activate', 'deactivate', 'cleanup', 'shutdown')


class LifecycleError(ValueError):
    """A transition that cannot be made (unknown, or not valid from the node's state)."""


def check(state: str, label: str):
    """LifecycleError unless ``label`` is a valid transition from ``state``; the message
    names what is valid."""
    if state not in TRANSITIONS:
        raise LifecycleError(f'unknown state {state!r}; the states are {", ".join(STATES)}')
    valid = TRANSITIONS[state]
    if label not in valid:
        what = 'unknown transition' if label not in LABELS else 'not valid'
        raise LifecycleError(f'{label!r}: {what} from {state}; valid there: '
                             f'{", ".join(valid) or "none (finalized)"}')


def goal(state: str, label: str) -> str:
    """The state a valid transition leads to."""
    check(state, label)
    return TRANSITIONS[state][label]


@dataclasses.dataclass
class Outcome:
    """What a manager's plan did: the steps made [(node, transition)], and where it stopped
    (``failed``: (node, transition, why); None: every step succeeded)."""

    done: list = dataclasses.field(default_factory=list)
    failed: tuple | None = None

    @property
    def ok(self) -> bool:
        return self.failed is None

    def why(self) -> str:
        if self.failed is None:
            return ''
        node, label, why = self.failed
        return f'{node}: {label} failed' + (f': {why}' if why else '')


Change = Callable[[str, str], tuple[bool, str]]  # (node, transition) -> (success, why)


def bring_up(nodes: Sequence[str], change: Change, states: dict[str, str]) -> Outcome:
    """Configure every node of ``nodes`` in order, then activate them in order (a node
    already there is skipped). ``states``: node -> its state, kept up to date. On a failed
    transition the bring-up stops there and every node it brought up is taken down again
    (:func:`take_down`): the outcome says which node and why."""
    out = Outcome()
    for label, want in (('configure', 'inactive'), ('activate', 'active')):
        for n in nodes:
            st = states.get(n, 'unconfigured')
            if st == want or (label == 'configure' and st == 'active'):
                continue
            ok, why = _step(n, label, change, states)
            if not ok:
                out.failed = (n, label, why)
                take_down([m for m in nodes if (m, 'configure') in out.done], change, states)
                return out
            out.done.append((n, label))
    return out


def take_down(nodes: Sequence[str], change: Change, states: dict[str, str],
              cleanup: bool = True) -> Outcome:
    """In reverse order: deactivate every active node (each fades to silence), then clean
    up every inactive one (``cleanup``). A failure is noted and the rest still goes down."""
    out = Outcome()
    steps = [('deactivate', 'active')] + ([('cleanup', 'inactive')] if cleanup else [])
    for label, when in steps:
        for n in reversed(list(nodes)):
            if states.get(n) != when:
                continue
            ok, why = _step(n, label, change, states)
            if ok:
                out.done.append((n, label))
            elif out.failed is None:
                out.failed = (n, label, why)
    return out


def _step(node: str, label: str, change: Change, states: dict[str, str]) -> tuple[bool, str]:
    st = states.get(node, 'unconfigured')
    try:
        check(st, label)
    except LifecycleError as exc:
        return False, str(exc)
    ok, why = change(node, label)
    if ok:
        states[node] = TRANSITIONS[st][label]
    return ok, why
