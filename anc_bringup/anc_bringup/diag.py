"""The /diagnostics messages of the graph's nodes, as diagnostic_updater and the aggregator
expect them: every status named ``<node>: <task>`` with a ``hardware_id`` (the audio
interface, or ``none``), levels OK / WARN / ERROR for what they mean, the frame rate as a
frequency status; a node's status (``<node>: status``) and one ``anc_controller: event``
status per runtime event (as the controller node publishes them and ``anc rerun`` writes
them into its bag). Bags recorded with the names ``anc_controller`` and
``anc_controller/event`` still read (:func:`canonical`)."""

from __future__ import annotations

import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from anc_core import health
from anc_core.throttle import Every  # noqa: F401  (the nodes' rate limit)

from . import codec

OK, WARN, ERROR, STALE = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR,
                          DiagnosticStatus.STALE)
LEVEL = {health.OK: OK, health.WARN: WARN, health.ERROR: ERROR, health.STALE: STALE}
NO_HARDWARE = 'none'
QUIET = ('swap', 'fade', 'identified')  # events that are news, not warnings


def name(node: str, task: str) -> str:
    """diagnostic_updater's status name: ``<node>: <task>``."""
    return f'{node}: {task}'


EVENT = name('anc_controller', 'event')
CONTROLLER_STATUS = name('anc_controller', 'status')
_LEGACY = {'anc_controller/event': EVENT, 'anc_controller': CONTROLLER_STATUS}


def canonical(status_name: str) -> str:
    """A status name as this version writes it (an older bag's names mapped)."""
    return _LEGACY.get(status_name, status_name)


def status(name: str, message: str, values: dict, level=OK,
           hardware_id: str = NO_HARDWARE) -> DiagnosticStatus:
    return DiagnosticStatus(name=name, hardware_id=hardware_id, message=message, level=level,
                            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])


def event_status(ev, text: str | None = None, extra: dict | None = None,
                 hardware_id: str = NO_HARDWARE) -> DiagnosticStatus:
    """``ev`` (an anc_core.session event) with its fields as key-values; a guard's hold is
    an ERROR, a trip or a refusal a WARN, news (a swap, a fade, a model) OK."""
    level = OK if ev.kind in QUIET else ERROR if ev.kind == 'hold' else WARN
    return status(EVENT, str(ev) if text is None else text, {**ev.as_dict(), **(extra or {})},
                  level, hardware_id)


def frame_rate(node: str, rate: health.FrameRate, now: float, expected_hz: float | None,
               hardware_id: str = NO_HARDWARE, extra: dict | None = None) -> DiagnosticStatus:
    """``<node>: frame rate``, a frequency status (see :class:`anc_core.health.FrameRate`)."""
    level, message, values = rate.judge(now, expected_hz)
    return status(name(node, 'frame rate'), message, {**values, **(extra or {})},
                  LEVEL[level], hardware_id)


def report(node: str, message: str, values: dict, level, rate: health.FrameRate,
           expected_hz: float | None, hardware_id: str = NO_HARDWARE, extra: dict | None = None,
           **stamp) -> DiagnosticArray:
    """A node's two statuses in one array: ``<node>: status`` (its values; the scalars
    only) and ``<node>: frame rate`` (``extra`` beside its counts)."""
    values = {k: v for k, v in values.items() if not isinstance(v, (dict, list))}
    return array(status(name(node, 'status'), message, values, level, hardware_id),
                 frame_rate(node, rate, time.monotonic(), expected_hz, hardware_id, extra),
                 **stamp)


def array(*st: DiagnosticStatus, sample: int | None = None, fs: int = 1) -> DiagnosticArray:
    """Statuses, stamped with the session time of ``sample`` (None: unstamped)."""
    msg = DiagnosticArray(status=list(st))
    if sample is not None:
        msg.header.stamp = codec.stamp_of(sample, fs)
    return msg
