"""Running rates for the actors' metrics: current (a sliding window) beside lifetime averages."""
from __future__ import annotations

import collections
import time

RATE_WINDOW_S = 10.0      # env_steps_per_s is over the last 10 s (env_steps_per_s_lifetime: since the start)


class WindowedRate:
    """Events per second over the last ``window_s`` seconds (what ``lsp status`` shows: an outage shows at once),
    beside the lifetime average. ``add(now, total)`` records a running total at time ``now``; ``rate(now)`` is the
    increase since the last record at or before ``now - window_s`` (the start, 0, when none is that old) divided by
    the window, or by the time since the start while the run is younger than the window."""

    def __init__(self, window_s: float = 10.0, start: float | None = None) -> None:
        if not window_s > 0:
            raise ValueError(f"WindowedRate.window_s must be > 0, got {window_s}")
        self.window_s = window_s
        self.start = time.monotonic() if start is None else start
        self._points: collections.deque = collections.deque([(self.start, 0)])
        self.total = 0

    def add(self, now: float, total: int) -> None:
        self._points.append((now, total))
        self.total = total
        while len(self._points) > 1 and self._points[1][0] <= now - self.window_s:
            self._points.popleft()          # keep one record at or before the window's start

    def rate(self, now: float) -> float:
        base = 0
        for t, total in self._points:
            if t > now - self.window_s:
                break
            base = total
        return (self.total - base) / max(min(self.window_s, now - self.start), 1e-9)

    def lifetime(self, now: float) -> float:
        return self.total / max(now - self.start, 1e-9)

    def metrics(self, now: float, name: str) -> dict:
        """``{name: rate over the window, name + "_lifetime": lifetime average}``, as actors report them."""
        return {name: self.rate(now), f"{name}_lifetime": self.lifetime(now)}
