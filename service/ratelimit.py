"""Rate limits: ingest per device token, registration per admin credential and client IP.

Ingest (issue 7, OWASP API4): a token bucket per device token.

A phone sends one ~1 s chunk a second; a replay of a recording as fast as the service
accepts sends a few dozen. ``rate`` chunks per second with a ``burst`` allowance caps what
one stolen or misbehaving token can push at ``rate`` times a phone's own pace, without
touching honest phones or replays. A refused request gets 429 with ``Retry-After`` (the
seconds until the bucket holds enough) and stores nothing.

Buckets live in the process (one API process, one set of buckets; with several API
processes each limits on its own, so the effective cap is multiplied by their number). The
table is bounded: the least recently used bucket is forgotten beyond ``max_keys``, which
only ever makes the limiter more lenient.

Registration (:class:`EnrollmentThrottle`, RELIABILITY_TESTS E4): the same buckets keyed by
the admin credential and by the client IP, so a leaked admin key or a flood from one
address enrolls at most ``burst + 60 x rate_per_min`` devices in an hour.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable

__all__ = ["EnrollmentThrottle", "RateLimiter"]

log = logging.getLogger(__name__)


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

    def refill(self, key: str) -> None:
        """Give ``key`` a full bucket again (an operator lifting a lock-out)."""
        with self._lock:
            self._buckets.pop(key, None)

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


class EnrollmentThrottle:
    """Registration throttling (RELIABILITY_TESTS E4): one token bucket per admin credential
    and one per client IP, ``rate_per_min`` registrations a minute after a ``burst``.

    Each refusal is counted (``refused`` by key kind, ``ip`` or ``admin``); the first
    refusal of a key, and then at most one every ``alert_interval_s``, is logged as a
    warning naming the key and how many were refused since its last warning: an
    enrollment flood shows in the logs without one line per refused request.
    """

    def __init__(
        self,
        rate_per_min: float,
        burst: float,
        *,
        alert_interval_s: float = 60.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.limiter = RateLimiter(rate_per_min / 60.0, burst, clock=clock)
        self.rate_per_min = float(rate_per_min)
        self.alert_interval_s = float(alert_interval_s)
        self.clock = clock
        self.refused: dict[str, int] = {"ip": 0, "admin": 0}
        self.alerts = 0
        self._last_alert: dict[str, float] = {}
        self._since_alert: dict[str, int] = {}
        self._lock = threading.Lock()

    @property
    def burst(self) -> float:
        return self.limiter.burst

    def per_hour(self) -> int | None:
        """Registrations one key can make in one hour, starting from a full bucket
        (``burst + rate x 60``); ``None`` when throttling is off."""
        if not self.limiter.enabled:
            return None
        return math.floor(self.limiter.burst + self.rate_per_min * 60.0)

    def take(self, kind: str, key: str) -> float | None:
        """Spend one registration of ``kind`` (``ip`` or ``admin``) ``key``: None if allowed,
        else seconds to wait (counted, and logged per the class docstring)."""
        wait_s = self.limiter.take(f"{kind}:{key}")
        if wait_s is not None:
            self._count(kind, key, wait_s)
        return wait_s

    def _count(self, kind: str, key: str, wait_s: float) -> None:
        name = f"{kind}:{key}"
        now = self.clock()
        with self._lock:
            self.refused[kind] = self.refused.get(kind, 0) + 1
            self._since_alert[name] = self._since_alert.get(name, 0) + 1
            last = self._last_alert.get(name)
            if last is not None and now - last < self.alert_interval_s:
                return
            count = self._since_alert.pop(name)
            self._last_alert[name] = now
            self.alerts += 1
        log.warning(
            "enrollment throttled: %s %s is over %g registrations/min (burst %g); "
            "%d refused since the last warning, retry in %.0f s",
            kind,
            key,
            self.rate_per_min,
            self.limiter.burst,
            count,
            wait_s,
        )
