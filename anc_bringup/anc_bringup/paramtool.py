"""``anc param get|set NODE NAME [VALUE]``: the parameter services that ``ros2 param`` uses.

A name the node does not have is refused with the node's own list (its ListParameters
service) and the nearest name, before anything is set."""

from __future__ import annotations

import os

import rclpy
import yaml
from rcl_interfaces.msg import ParameterType
from rcl_interfaces.srv import GetParameters, ListParameters, SetParameters
from rclpy.parameter import Parameter, parameter_value_to_python

from .params import unknown_names


def _call(node, srv_type, name: str, request, timeout: float):
    cli = node.create_client(srv_type, name)
    if not cli.wait_for_service(timeout_sec=timeout):
        raise RuntimeError(f'service {name} not available (is the node running?)')
    fut = cli.call_async(request)
    rclpy.spin_until_future_complete(node, fut, timeout_sec=timeout)
    if not fut.done():
        raise RuntimeError(f'service {name} did not answer within {timeout:g} s')
    return fut.result()


def _current(node, node_name: str, name: str, timeout: float):
    """The parameter's current value message, or RuntimeError naming the node's parameters
    and the nearest one when the node has no parameter ``name``."""
    base = f'/{node_name.lstrip("/")}'
    res = _call(node, GetParameters, f'{base}/get_parameters',
                GetParameters.Request(names=[name]), timeout)
    if res.values and res.values[0].type != ParameterType.PARAMETER_NOT_SET:
        return res.values[0]
    have = _call(node, ListParameters, f'{base}/list_parameters',
                 ListParameters.Request(), timeout).result.names
    raise RuntimeError(unknown_names(node_name, [name], have))


def get(node_name: str, name: str, timeout: float = 5.0):
    rclpy.init()
    node = rclpy.create_node(f'anc_param_{os.getpid()}')
    try:
        return parameter_value_to_python(_current(node, node_name, name, timeout))
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def set_(node_name: str, name: str, text: str, timeout: float = 5.0) -> tuple[bool, str]:
    """Set NAME from its text form. Strings stay strings (YAML would read 'off' as False);
    other types are parsed as YAML, like ``ros2 param set``."""
    rclpy.init()
    node = rclpy.create_node(f'anc_param_{os.getpid()}')
    try:
        is_string = _current(node, node_name, name, timeout).type == \
            ParameterType.PARAMETER_STRING
        value = text if is_string else yaml.safe_load(text)
        req = SetParameters.Request(parameters=[Parameter(name, value=value)
                                                .to_parameter_msg()])
        res = _call(node, SetParameters, f'/{node_name.lstrip("/")}/set_parameters', req,
                    timeout)
        r = res.results[0]
        return bool(r.successful), r.reason
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
