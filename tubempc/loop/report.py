"""When a service reports what it refused: at most one ``rejected`` event per interval, and
only when a count changed (a flood of bad input must not become a flood of events)."""

from __future__ import annotations

import time

__all__ = ["RejectionReport"]


class RejectionReport:
    """``update(counts)`` is True when a report is due: the counts changed since the last
    report and ``interval_s`` has passed (or ``force``); ``previous`` then holds the counts of
    the report before and ``new`` how much they grew in all. ``clock`` is injectable for tests
    (monotonic seconds)."""

    def __init__(self, interval_s: float = 0.5, clock=time.monotonic):
        self.interval_s = float(interval_s)
        self._clock = clock
        self.reported: tuple = ()
        self.previous: tuple = ()
        self._last = float("-inf")
        self.new = 0

    def update(self, counts, force: bool = False) -> bool:
        counts = tuple(counts)
        if counts == self.reported or self.reported == () and not any(counts):
            return False
        now = self._clock()
        if not force and now - self._last < self.interval_s:
            return False
        self.previous = self.reported or (0,) * len(counts)
        self.new = sum(counts) - sum(self.previous)
        self.reported, self._last = counts, now
        return True
