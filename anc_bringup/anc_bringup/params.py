"""Parameter descriptors with ranges, as the nodes declare them; typed coercion of values
that YAML or the command line typed differently; the check that every parameter given to a
node (``-p``, a params file) is one it has; and the nodes' tie to their launcher.

The tables themselves (name: (default, type, description, range)) are in ``graphparams``;
a node declares its table with :func:`declare`, which refuses a misspelled name with the
nearest valid one before anything else happens."""

from __future__ import annotations

import math
import signal
from collections.abc import Iterable

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)

from anc_core.argtypes import did_you_mean  # noqa: F401  (re-exported)

TYPE_NAMES = {ParameterType.PARAMETER_STRING: 'a string',
              ParameterType.PARAMETER_INTEGER: 'an integer',
              ParameterType.PARAMETER_DOUBLE: 'a number',
              ParameterType.PARAMETER_BOOL: 'true or false',
              ParameterType.PARAMETER_STRING_ARRAY: 'a list of strings'}


class ParameterNameError(ValueError):
    """A parameter name that the node does not have; the message lists the valid ones."""


def unknown_names(node: str, unknown: Iterable[str], valid: Iterable[str],
                  reserved: dict[str, str] | None = None) -> str:
    """The message for parameters ``unknown`` given to ``node``: each with its nearest valid
    name (or why it cannot be set, for a ``reserved`` one), then every valid name."""
    valid = sorted(set(valid))
    parts = []
    for name in unknown:
        if reserved and name in reserved:
            parts.append(f'{name!r} ({reserved[name]})')
            continue
        parts.append(f'{name!r}{did_you_mean(name, valid)}')
    many = 's' if len(parts) > 1 else ''
    return (f'{node} has no parameter{many} {", ".join(parts)}; its parameters are '
            f'{", ".join(valid)}')


def check_names(node: str, given: Iterable[str], valid: Iterable[str],
                reserved: dict[str, str] | None = None):
    """Raise ParameterNameError when a name in ``given`` is not in ``valid``, or is one of
    ``reserved`` (a parameter the node sets itself, e.g. from /anc/config)."""
    valid = set(valid)
    bad = [n for n in dict.fromkeys(given) if n not in valid or n in (reserved or {})]
    if bad:
        raise ParameterNameError(unknown_names(node, bad, valid - set(reserved or {}),
                                               reserved))


def declare(node, spec: dict, read_only: bool = False,
            reserved: dict[str, str] | None = None) -> dict:
    """Declare every parameter of ``spec`` (``name: (default, type, description, range)``)
    on ``node`` and return their values, coerced (:func:`coerce`). First, every parameter
    given to the node (``-p NAME:=VALUE``, a params file: the overrides rcl resolved for
    this node's name) must be one of them or one that rclpy declares itself
    (``use_sim_time``): a misspelled name raises ParameterNameError naming the nearest
    valid one, instead of being ignored. ``reserved``: names the node declares later and
    sets itself, refused with the reason."""
    # rclpy keeps the overrides of the node's context here (no public accessor in Jazzy);
    # declare_parameter reads them from the same place.
    given = list(getattr(node, '_parameter_overrides', {}))
    own = set(node.list_parameters([], 0).names)  # use_sim_time and rclpy's other own
    check_names(node.get_name(), given, set(spec) | own | set(reserved or {}), reserved)
    values = {}
    overrides = getattr(node, '_parameter_overrides', {})
    for name, (default, ptype, text, rng) in spec.items():
        if name in overrides:  # our message (name, type, range) before rclpy's own checks
            coerce(name, overrides[name].value, spec[name])
        rtext = (f' (one of {", ".join(rng)})' if _choices(rng) else
                 f' (range {rng[0]:g} .. {rng[1]:g})' if rng else '')
        node.declare_parameter(name, default, descriptor(
            text + rtext, ptype, read_only, dynamic=True, rng=None if _choices(rng) else rng))
        values[name] = coerce(name, node.get_parameter(name).value, spec[name])
    return values


def descriptor(text: str, ptype: int, read_only: bool = False, dynamic: bool = False,
               rng: tuple | None = None) -> ParameterDescriptor:
    """The descriptor ROS sees (``ros2 param describe``): the description, read-only, and
    ``rng`` as the integer or floating-point range of the declared type. ``dynamic``: any
    type is accepted at declaration and :func:`coerce` checks it (so that ``algorithm:=off``,
    which YAML reads as false, and ``seconds:=60``, an integer, work); rclpy then checks
    the range of a value of the declared type."""
    d = ParameterDescriptor(description=text, read_only=read_only, dynamic_typing=dynamic)
    if not dynamic:
        d.type = ptype
    if rng and ptype == ParameterType.PARAMETER_DOUBLE:
        d.floating_point_range = [FloatingPointRange(from_value=float(rng[0]),
                                                     to_value=float(rng[1]))]
    elif rng and ptype == ParameterType.PARAMETER_INTEGER:
        d.integer_range = [IntegerRange(from_value=int(rng[0]), to_value=int(rng[1]), step=1)]
    return d


def _choices(rng) -> bool:
    """A string parameter's range is the tuple of its choices."""
    return bool(rng) and all(isinstance(c, str) for c in rng)


def coerce(name: str, value, spec: tuple):
    """``value`` as the declared type of ``spec = (default, type, description, range)``,
    or ValueError naming the parameter, the expected type and the range (for a string:
    the tuple of its choices)."""
    _, ptype, _, rng = spec
    if _choices(rng):
        value = coerce(name, value, spec[:3] + (None,))
        if value not in rng:
            raise ValueError(f'{name} must be one of {", ".join(rng)}, got {value!r}'
                             f'{did_you_mean(value, rng)}')
        return value
    rtext = f' in {rng[0]:g} .. {rng[1]:g}' if rng else ''
    want = f'{name} must be {TYPE_NAMES[ptype]}{rtext}, got {value!r}'
    if ptype == ParameterType.PARAMETER_STRING_ARRAY:
        if not isinstance(value, (list, tuple)) or \
                not all(isinstance(v, str) for v in value):
            raise ValueError(want)
        return list(value)
    if ptype == ParameterType.PARAMETER_STRING:
        if isinstance(value, bool):  # YAML 1.1: off/no/false -> False, on/yes/true -> True
            return 'off' if not value else 'on'
        if not isinstance(value, str):
            raise ValueError(want)
        return value
    if ptype == ParameterType.PARAMETER_BOOL:
        if isinstance(value, str) and value.lower() in ('true', 'false'):
            return value.lower() == 'true'
        if not isinstance(value, bool):
            raise ValueError(want)
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(want)
    if ptype == ParameterType.PARAMETER_INTEGER:
        if int(value) != value:
            raise ValueError(want)
        value = int(value)
    else:
        value = float(value)
        if math.isnan(value):
            raise ValueError(want)
    if rng and not rng[0] <= value <= rng[1]:
        raise ValueError(want)
    return value


LAUNCHER_PID = 'ANC_LAUNCHER_PID'  # set by anc launch for the nodes it starts


def exit_with_parent(sig: int = signal.SIGTERM):
    """The nodes' tie to a launcher (``anc_core.procs.exit_with_parent``: ``sig`` when the
    parent dies), imported when called: the recorder and replay, which use this module too,
    do not load the core's controllers at start-up. A launcher that died while the node was
    still starting (before the tie) is noticed too: ``anc launch`` names itself in
    ANC_LAUNCHER_PID, and a node whose parent is no longer that process ends at once."""
    import os

    from anc_core.procs import exit_with_parent as tie

    tie(sig)
    launcher = os.environ.pop(LAUNCHER_PID, '')  # for this process only, not its children
    if launcher.isdigit() and os.getppid() != int(launcher):
        os.kill(os.getpid(), sig)


def stop_on_signals(done, sigs=(signal.SIGINT, signal.SIGTERM)):
    """Make the first SIGINT or SIGTERM set ``done`` (a ``threading.Event``): the node ends
    its work at the next frame, with its report and files, instead of being interrupted
    wherever it stands; a second one interrupts it (KeyboardInterrupt). For nodes that
    init rclpy with ``SignalHandlerOptions.NO``."""
    def on_signal(signum, frame):
        if done.is_set():
            raise KeyboardInterrupt
        done.set()

    for sig in sigs:
        signal.signal(sig, on_signal)


class HostParameters:
    """The parameter callbacks of a node over a controller host
    (:class:`anc_core.host.ControllerHost`; the controller node and the audio node): a
    set of values is coerced and checked whole by the host (refused with the reason,
    ``refused`` counted), then applied after rclpy has set them. ``fixed``: names refused
    while the node runs; ``lock``: held around the host's apply (the audio loop's);
    ``host`` None refuses every set with ``why_none``; ``on_refused(text)``: told of each
    refusal."""

    def __init__(self, node, host, spec: dict, fixed=(), lock=None, why_none: str = '',
                 on_refused=None):
        self.node, self.host, self.spec = node, host, spec
        self.fixed, self.lock, self.why_none = set(fixed), lock, why_none
        self.on_refused = on_refused or (lambda text: None)
        self.refused = 0
        node.add_on_set_parameters_callback(self.on_set)
        node.add_post_set_parameters_callback(self.post_set)

    def on_set(self, params) -> SetParametersResult:
        if self.host is None:
            return SetParametersResult(successful=False, reason=self.why_none)
        new = self.host.p.as_dict()
        try:
            for prm in params:
                if prm.name in self.fixed:
                    raise ValueError(f'{prm.name} is fixed while the node runs')
                if prm.name in self.spec:
                    new[prm.name] = coerce(prm.name, prm.value, self.spec[prm.name])
            self.host.check(new)
        except ValueError as exc:  # (ControllerError is one)
            self.refused += 1
            self.on_refused(f'rejected parameters: {exc}')
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def post_set(self, params):
        if self.host is None:
            return
        values = {prm.name: coerce(prm.name, self.node.get_parameter(prm.name).value,
                                   self.spec[prm.name]) for prm in params
                  if prm.name in self.spec and prm.name not in self.fixed}
        if self.lock is None:
            self.host.apply(values)
        else:
            with self.lock:  # builds out of the cycle; the swap lands at a frame
                self.host.apply(values)
