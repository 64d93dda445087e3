"""Parameter descriptors with ranges, as the nodes declare them."""

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor


def descriptor(text: str, ptype: int, read_only: bool = False, frange=None,
               irange=None) -> ParameterDescriptor:
    d = ParameterDescriptor(description=text, type=ptype, read_only=read_only)
    if frange:
        d.floating_point_range = [FloatingPointRange(from_value=frange[0], to_value=frange[1])]
    if irange:
        d.integer_range = [IntegerRange(from_value=irange[0], to_value=irange[1], step=1)]
    return d
