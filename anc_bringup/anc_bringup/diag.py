"""The /diagnostics messages of the graph's nodes: a node's status, and one
``anc_controller/event`` status per runtime event (as the controller node publishes them
and ``anc rerun`` writes them into its bag)."""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from anc_core.throttle import Every  # noqa: F401  (the nodes' rate limit)

from . import codec

OK, WARN, STALE = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.STALE
EVENT = 'anc_controller/event'
QUIET = ('swap', 'fade', 'identified')  # events that are news, not warnings


def status(name: str, message: str, values: dict, level=OK,
           hardware_id: str = 'anc') -> DiagnosticStatus:
    return DiagnosticStatus(name=name, hardware_id=hardware_id, message=message, level=level,
                            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])


def event_status(ev, text: str | None = None, extra: dict | None = None) -> DiagnosticStatus:
    """``ev`` (an anc_core.session event) with its fields as key-values."""
    return status(EVENT, str(ev) if text is None else text, {**ev.as_dict(), **(extra or {})},
                  OK if ev.kind in QUIET else WARN)


def array(st: DiagnosticStatus, sample: int | None = None, fs: int = 1) -> DiagnosticArray:
    """One status, stamped with the session time of ``sample`` (None: unstamped)."""
    msg = DiagnosticArray(status=[st])
    if sample is not None:
        msg.header.stamp = codec.stamp_of(sample, fs)
    return msg

