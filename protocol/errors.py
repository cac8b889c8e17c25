"""The refusals the protocol defines: an HTTP status, a machine-readable ``code``, a ``detail``.

A refused request is answered ``{"detail": ..., "code": ...}`` with the class's
status (CONTRACT §5); a refused zenoh message is remembered with the same
``code`` and ``detail`` for the device's ``status`` answer. The service's other
errors (:mod:`service.errors`) subclass :class:`ServiceError`, and
:func:`service.errors.install_exception_handlers` maps them all to responses.

Bad input is also a ``ValueError`` (:class:`InvalidInput` and its children
subclass it), as in the rest of quaketag.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = [
    "BadRequest",
    "InvalidInput",
    "ServiceError",
    "WireError",
    "WireFormatError",
    "validation_details",
]


class ServiceError(Exception):
    """Base class: an HTTP status, a ``code`` and a ``detail`` (a sentence, or a list)."""

    status_code = 500
    code = "internal_error"

    def __init__(
        self,
        detail: str | list[Any],
        *,
        code: str | None = None,
        headers: Mapping[str, str] | None = None,
    ) -> None:
        super().__init__(detail if isinstance(detail, str) else str(detail))
        self.detail = detail
        if code is not None:
            self.code = code
        self.headers = dict(headers or {})

    def body(self) -> dict[str, Any]:
        """The JSON body of the HTTP response."""
        return {"detail": self.detail, "code": self.code}


class BadRequest(ServiceError):
    """400: the request cannot be parsed (malformed JSON or binary frames, a bad key)."""

    status_code = 400
    code = "bad_request"


class InvalidInput(ServiceError, ValueError):
    """422: the request parses but its content breaks a rule (NaN, lengths, ranges)."""

    status_code = 422
    code = "invalid_input"


class WireError(InvalidInput):
    """422: a chunk or noise message breaks the wire format's rules (:mod:`protocol.wire`).

    ``code`` names the rule: ``non_finite_sample``, ``axis_length_mismatch``,
    ``stamps_not_increasing``, ``too_many_samples``, ``timestamp_out_of_range``, ...
    """

    code = "invalid_frame"


class WireFormatError(WireError):
    """400: bytes that are not a frame at all (bad magic, truncated, invalid JSON)."""

    status_code = 400
    code = "malformed_frame"


def validation_details(errors: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """pydantic errors reduced to JSON-safe ``{loc, msg, type}``.

    The rejected ``input`` is dropped on purpose: it may be NaN (not JSON) or a
    megabyte of samples.
    """
    return [
        {"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": e.get("type")}
        for e in errors
    ]
