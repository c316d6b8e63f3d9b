"""Exceptions of the client: one class per HTTP status the API answers with.

Every error response of Apprentice is an RFC 9457 ``application/problem+json``
body; :class:`APIError` carries its members (``type``, ``title``, ``status``,
``detail``, ``instance``, the field ``errors`` of a validation problem, and any
other extension member in ``extensions``).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timezone
from email.utils import parsedate_to_datetime
from typing import Any

import httpx


class ApprenticeError(Exception):
    """Base class of every exception raised by this client."""


class TransportError(ApprenticeError):
    """The server could not be reached or did not answer (after any retries).

    The underlying :mod:`httpx` exception is the ``__cause__``.
    """


class ModelFitFailed(ApprenticeError):
    """A latent model's fit ended with ``status: "failed"``."""

    def __init__(self, model_id: int, error: str | None) -> None:
        super().__init__(f"model {model_id} failed: {error or 'no reason given'}")
        self.model_id = model_id
        self.error = error


@dataclass(frozen=True)
class FieldError:
    """One offending field of a rejected request, e.g. ``demonstrations[0].context[1]``."""

    field: str
    message: str


_PROBLEM_MEMBERS = frozenset({"type", "title", "status", "detail", "instance", "errors"})


class APIError(ApprenticeError):
    """The server answered with an error status.

    Attributes:
        status: HTTP status code.
        type: problem type URI reference, e.g. ``/problems/validation``.
        title: short summary of the problem type.
        detail: explanation of this occurrence.
        instance: URI reference of this occurrence, when the server sends one.
        errors: offending fields (validation problems).
        extensions: every other member of the problem body.
        response: the HTTP response.
    """

    def __init__(self, response: httpx.Response, problem: dict[str, Any]) -> None:
        self.response = response
        self.status: int = response.status_code
        self.type: str = str(problem.get("type", "about:blank"))
        self.title: str = str(problem.get("title", response.reason_phrase))
        self.detail: str = str(problem.get("detail", ""))
        self.instance: str | None = problem.get("instance")
        self.errors: list[FieldError] = [
            FieldError(str(item.get("field", "")), str(item.get("message", "")))
            for item in problem.get("errors") or []
            if isinstance(item, dict)
        ]
        self.extensions: dict[str, Any] = {
            key: value for key, value in problem.items() if key not in _PROBLEM_MEMBERS
        }
        request = response.request
        super().__init__(
            f"{self.status} {self.title}: {self.detail or self.type}"
            f" ({request.method} {request.url.path})"
        )

    @property
    def fields(self) -> list[str]:
        """Names of the offending fields, in the server's order."""
        return [error.field for error in self.errors]


class BadRequest(APIError):
    """400: the request could not be parsed (malformed JSON, a non-integer id, ...)."""


class Unauthorized(APIError):
    """401: missing or wrong bearer token."""


class Forbidden(APIError):
    """403: the token may not do this."""


class NotFound(APIError):
    """404: unknown task, model, run, trial or route."""


class MethodNotAllowed(APIError):
    """405: the route exists but not with this method."""


class Conflict(APIError):
    """409: e.g. a different tell of a finished trial, or an ask on an unready model's run."""


class PayloadTooLarge(APIError):
    """413: the request body is over the server's limit."""


class UnsupportedMediaType(APIError):
    """415: the body was not sent as ``application/json``."""


class ValidationError(APIError):
    """422: the body or query was refused; :attr:`errors` names the fields."""


class RateLimited(APIError):
    """429: too many requests; :attr:`retry_after` is the wait in seconds, if given."""

    def __init__(self, response: httpx.Response, problem: dict[str, Any]) -> None:
        super().__init__(response, problem)
        self.retry_after: float | None = retry_after_seconds(response)


class ServerError(APIError):
    """5xx: the server failed (after any retries of an idempotent request)."""


class NotImplementedByServer(ServerError):
    """501: this version of the server does not implement the feature yet."""


class ServiceUnavailable(ServerError):
    """503: the server is not ready, e.g. its database is unreachable."""


_BY_STATUS: dict[int, type[APIError]] = {
    400: BadRequest,
    401: Unauthorized,
    403: Forbidden,
    404: NotFound,
    405: MethodNotAllowed,
    409: Conflict,
    413: PayloadTooLarge,
    415: UnsupportedMediaType,
    422: ValidationError,
    429: RateLimited,
    501: NotImplementedByServer,
    503: ServiceUnavailable,
}


def error_for(response: httpx.Response) -> APIError:
    """Build the exception for an error response (its problem body parsed when present)."""
    try:
        body = response.json()
    except ValueError:
        body = None
    problem = body if isinstance(body, dict) else {"detail": response.text.strip()}
    status = response.status_code
    cls = _BY_STATUS.get(status) or (ServerError if status >= 500 else APIError)
    return cls(response, problem)


def retry_after_seconds(response: httpx.Response) -> float | None:
    """The ``Retry-After`` header in seconds (delta-seconds or an HTTP date), if any."""
    value = response.headers.get("retry-after")
    if value is None:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, (when - datetime.now(timezone.utc)).total_seconds())
