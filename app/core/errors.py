"""Service-level errors; the API maps each to one HTTP status (see app.main)."""

from __future__ import annotations


class ServiceError(Exception):
    status_code = 400

    def __init__(self, message: str, **extra):
        super().__init__(message)
        self.message = message
        self.extra = extra


class NotFound(ServiceError):
    status_code = 404


class Forbidden(ServiceError):
    status_code = 403


class Conflict(ServiceError):
    status_code = 409


class Invalid(ServiceError):
    """Bad input: ``problems`` is a list of {channel/field, row, message} dicts."""

    status_code = 422

    def __init__(self, message: str, problems: list[dict] | None = None):
        super().__init__(message, problems=problems or [])
        self.problems = problems or []


class Gone(ServiceError):
    """It existed and was deleted on purpose (a raw file past its retention)."""

    status_code = 410


class PayloadTooLarge(ServiceError):
    status_code = 413


class TooManyRequests(ServiceError):
    """A quota or throttle: the answer carries ``Retry-After`` (whole seconds)."""

    status_code = 429

    def __init__(self, message: str, retry_after_s: float):
        super().__init__(message, retry_after=max(1, int(-(-retry_after_s // 1))))
        self.retry_after = self.extra["retry_after"]


class SandboxMissing(ServiceError):
    """A tenant's FMU cannot run: the FMU sandbox does not start on this host (the message says
    why and what to enable). Not the client's fault, and not passing: no Retry-After."""

    status_code = 503
