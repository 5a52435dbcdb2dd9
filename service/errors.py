"""Domain errors of the service. Plain exceptions; :mod:`service.main` maps them to HTTP."""

from __future__ import annotations

__all__ = [
    "BadRequest",
    "Busy",
    "Conflict",
    "InvalidInput",
    "NotReady",
    "ResourceNotFound",
    "ServiceError",
    "TimedOut",
    "TooLarge",
]


class ServiceError(Exception):
    """Base class: ``field`` names the offending input (or None), ``message`` says why."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.message = message
        self.field = field


class InvalidInput(ServiceError):
    """The request is well-formed HTTP but its content is wrong (→ 422)."""


class ResourceNotFound(ServiceError):
    """Unknown session, frame or model — or one that belongs to another tenant (→ 404)."""


class Conflict(ServiceError):
    """The request contradicts the current state, e.g. a closed session (→ 409)."""


class BadRequest(ServiceError):
    """The body cannot be parsed, e.g. malformed multipart (→ 400)."""


class TimedOut(ServiceError):
    """The request's body did not arrive in time (→ 408)."""


class TooLarge(ServiceError):
    """A body or an archive exceeds a configured limit (→ 413)."""


class NotReady(ServiceError):
    """The service cannot do this yet, e.g. no model is active (→ 503)."""


class Busy(NotReady):
    """The resource is busy now; retry after ``retry_after_s`` seconds (→ 503 + Retry-After)."""

    def __init__(self, message: str, field: str | None = None, retry_after_s: int = 1):
        super().__init__(message, field)
        self.retry_after_s = retry_after_s
