"""Per-device ingest rate limits: a token bucket per device token (issue 7, OWASP API4).

A phone sends one ~1 s chunk a second; a replay of a recording as fast as the service
accepts sends a few dozen. ``rate`` chunks per second with a ``burst`` allowance caps what
one stolen or misbehaving token can push at ``rate`` times a phone's own pace, without
touching honest phones or replays. A refused request gets 429 with ``Retry-After`` (the
seconds until the bucket holds enough) and stores nothing.

Buckets live in the process (one API process, one set of buckets; with several API
processes each limits on its own, so the effective cap is multiplied by their number). The
table is bounded: the least recently used bucket is forgotten beyond ``max_keys``, which
only ever makes the limiter more lenient.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable

__all__ = ["RateLimiter"]


class RateLimiter:
    """Token buckets keyed by a string (the device's token hash); ``rate`` <= 0: no limit."""

    def __init__(
        self,
        rate_per_s: float,
        burst: float,
        *,
        max_keys: int = 100_000,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if burst < 1 and rate_per_s > 0:
            raise ValueError(f"a rate limit needs a burst of at least 1, got {burst}")
        self.rate = float(rate_per_s)
        self.burst = float(burst)
        self.max_keys = max_keys
        self.clock = clock
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()
        self._lock = threading.Lock()

    @property
    def enabled(self) -> bool:
        return self.rate > 0

    def take(self, key: str, cost: float = 1.0) -> float | None:
        """Spend ``cost`` from ``key``'s bucket: None if allowed, else seconds to wait.

        A cost larger than the burst can never be paid at once: it is refused with the
        time the whole burst takes to refill (the client should send smaller batches).
        """
        if not self.enabled:
            return None
        now = self.clock()
        with self._lock:
            level, stamp = self._buckets.pop(key, (self.burst, now))
            level = min(self.burst, level + (now - stamp) * self.rate)
            if cost <= level:
                self._buckets[key] = (level - cost, now)
                refused = None
            else:
                self._buckets[key] = (level, now)
                missing = min(cost, self.burst) - level
                refused = max(missing / self.rate, 1.0 / self.rate)
            while len(self._buckets) > self.max_keys:
                self._buckets.popitem(last=False)
        return refused

    @staticmethod
    def retry_after_header(wait_s: float) -> str:
        """``Retry-After`` in whole seconds, rounded up (RFC 9110 §10.2.3)."""
        return str(max(1, math.ceil(wait_s)))
