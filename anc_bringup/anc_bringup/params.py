"""Parameter descriptors with ranges, as the nodes declare them; typed coercion of values
that YAML or the command line typed differently; and the nodes' tie to their launcher."""

from __future__ import annotations

import math
import signal

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
)

from anc_core.procs import exit_with_parent  # noqa: F401  (the nodes' tie to a launcher)

TYPE_NAMES = {ParameterType.PARAMETER_STRING: 'a string',
              ParameterType.PARAMETER_INTEGER: 'an integer',
              ParameterType.PARAMETER_DOUBLE: 'a number',
              ParameterType.PARAMETER_BOOL: 'true or false'}


def descriptor(text: str, ptype: int, read_only: bool = False, frange=None,
               irange=None, dynamic: bool = False) -> ParameterDescriptor:
    """``dynamic``: accept any type at declaration and let :func:`coerce` check it (so that
    ``algorithm:=off``, which YAML reads as false, and ``seconds:=60``, an integer, work)."""
    if dynamic:
        return ParameterDescriptor(description=text, read_only=read_only,
                                   dynamic_typing=True)
    d = ParameterDescriptor(description=text, type=ptype, read_only=read_only)
    if frange:
        d.floating_point_range = [FloatingPointRange(from_value=frange[0], to_value=frange[1])]
    if irange:
        d.integer_range = [IntegerRange(from_value=irange[0], to_value=irange[1], step=1)]
    return d


def coerce(name: str, value, spec: tuple):
    """``value`` as the declared type of ``spec = (default, type, description, range)``,
    or ValueError naming the parameter, the expected type and the range."""
    _, ptype, _, rng = spec
    rtext = f' in {rng[0]:g} .. {rng[1]:g}' if rng else ''
    want = f'{name} must be {TYPE_NAMES[ptype]}{rtext}, got {value!r}'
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
