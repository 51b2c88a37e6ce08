"""The errors of the client: one for what the server refused, one for a server out of reach,
one for a server whose TLS certificate cannot be verified.

Every refusal of the server is one JSON envelope, ``{"error": "<code>", "detail": "...",
"field": "..."}`` (``docs/protocol.md``, section 2); :class:`ApiError` carries it as ``code``,
``message`` and ``field``, with the HTTP ``status`` and the ``Retry-After`` the server gave.
"""

from __future__ import annotations

from typing import Any, Optional

#: Error codes that mean "try again later", not "this request is wrong" (as the server's
#: ``qbatch_core::wire::is_transient``).
TRANSIENT_CODES = frozenset({"overloaded", "storage_full", "internal", "rate_limited"})

#: HTTP statuses the client retries (after ``Retry-After`` when the server gives one).
RETRY_STATUSES = frozenset({408, 429, 500, 502, 503, 504, 507})


class QbatchError(Exception):
    """The base of every error this package raises on purpose."""


class ApiError(QbatchError):
    """The server refused a request: its HTTP status and its error envelope."""

    def __init__(
        self,
        status: int,
        code: str,
        message: str,
        field: Optional[str] = None,
        retry_after: Optional[float] = None,
        method: str = "",
        url: str = "",
    ) -> None:
        self.status = status
        self.code = code
        self.message = message
        self.field = field
        self.retry_after = retry_after
        self.method = method
        self.url = url
        where = f" ({method} {url})" if method else ""
        blame = f" [field {field}]" if field else ""
        super().__init__(f"{status} {code}: {message}{blame}{where}")

    @property
    def transient(self) -> bool:
        """Whether retrying later can succeed (load, storage, rate limit, a server error)."""
        return self.status in RETRY_STATUSES or self.code in TRANSIENT_CODES

    @property
    def denied(self) -> bool:
        """Whether the token is missing, unknown or without the right to this resource."""
        return self.status in (401, 403)

    @classmethod
    def from_response(
        cls, status: int, body: bytes, retry_after: Optional[float], method: str, url: str
    ) -> "ApiError":
        """The error of a response: its envelope, or the status and the body's start when the
        body is not an envelope (a proxy's page, say)."""
        import json

        code, message, field = str(status), body[:200].decode("utf-8", "replace"), None
        try:
            envelope: Any = json.loads(body)
        except ValueError:
            envelope = None
        if isinstance(envelope, dict) and isinstance(envelope.get("error"), str):
            code = envelope["error"]
            message = str(envelope.get("detail", ""))
            f = envelope.get("field")
            field = f if isinstance(f, str) else None
        return cls(status, code, message, field, retry_after, method, url)


class Unreachable(QbatchError):
    """The server could not be reached (connection refused or dropped, a timeout), after the
    retries the client's :class:`~qbatch.retry.RetryPolicy` allows."""

    def __init__(self, message: str, method: str = "", url: str = "") -> None:
        self.method = method
        self.url = url
        super().__init__(f"{message} ({method} {url})" if method else message)


class UntrustedCertificate(QbatchError):
    """The server's TLS certificate cannot be verified (an unknown CA, another host's name, an
    expired certificate): no retry can succeed. ``reason`` is OpenSSL's, and the message names
    the fix (usually ``ca_cert`` / ``--ca-cert`` with the CA that signed it)."""

    def __init__(self, base_url: str, reason: str, fix: str) -> None:
        self.base_url = base_url
        self.reason = reason
        super().__init__(f"cannot verify the server's TLS certificate for {base_url} ({reason}): {fix}")
