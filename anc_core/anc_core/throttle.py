"""At most one report per period per kind: a flood (of foreign frames, of malformed ones,
of deadline misses) must not become a flood of logs and diagnostics."""

from __future__ import annotations


class Every:
    def __init__(self, period: float = 1.0):
        self.period = period
        self.last: dict[str, float] = {}
        self.held: dict[str, int] = {}

    def __call__(self, key: str, now: float) -> int | None:
        """None: hold this one back; else how many this report stands for (itself and
        those held back since the last one)."""
        n = self.held.get(key, 0) + 1
        if now - self.last.get(key, -1e18) < self.period:
            self.held[key] = n
            return None
        self.last[key], self.held[key] = now, 0
        return n
