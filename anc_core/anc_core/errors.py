"""The core's error types that more than one layer raises."""

from __future__ import annotations


class ControllerError(ValueError):
    """Unknown algorithm, bad configuration, or a contract violation."""
