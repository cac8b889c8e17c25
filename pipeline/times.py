"""Time stamps at the edges: UNIX epoch seconds to ISO-8601 UTC strings (CONTRACT §3)."""

from datetime import UTC, datetime


def iso_utc(epoch_s: float) -> str:
    """ISO-8601 UTC with milliseconds and a trailing ``Z``: ``2027-01-01T00:00:30.000Z``."""
    stamp = datetime.fromtimestamp(epoch_s, tz=UTC)
    return stamp.strftime("%Y-%m-%dT%H:%M:%S.") + f"{stamp.microsecond // 1000:03d}Z"
