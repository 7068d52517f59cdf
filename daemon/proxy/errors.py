"""Errors the proxy returns, in vLLM's OpenAI error shape.

vLLM 0.32 answers ``{"error": {"message", "type", "param", "code"}}`` (``ErrorResponse`` /
``ErrorInfo`` in ``vllm/entrypoints/serve/engine/protocol.py``), with ``code`` the HTTP status;
in a stream the same object follows ``data: `` and is followed by ``data: [DONE]``.
"""

from __future__ import annotations

import json


class ProxyError(Exception):
    """A request the proxy answers itself with ``status`` and an OpenAI-style error body."""

    def __init__(
        self,
        status: int,
        message: str,
        err_type: str,
        *,
        param: str | None = None,
        headers: tuple[tuple[bytes, bytes], ...] = (),
    ) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.err_type = err_type
        self.param = param
        self.headers = headers

    def body(self) -> bytes:
        return error_body(self.status, self.message, self.err_type, self.param)


def error_body(status: int, message: str, err_type: str, param: str | None = None) -> bytes:
    """The JSON body of an error response (vLLM ``ErrorResponse``)."""
    info = {"message": message, "type": err_type, "param": param, "code": status}
    return json.dumps({"error": info}, separators=(",", ":")).encode()


def sse_error_event(status: int, message: str, err_type: str) -> bytes:
    """The events that end a stream that failed after its first byte."""
    return b"data: " + error_body(status, message, err_type) + b"\n\ndata: [DONE]\n\n"


def bad_request(message: str, param: str | None = None) -> ProxyError:
    return ProxyError(400, message, "BadRequestError", param=param)


def not_found(message: str, param: str | None = None) -> ProxyError:
    return ProxyError(404, message, "NotFoundError", param=param)


def too_large(limit_bytes: int) -> ProxyError:
    return ProxyError(
        413,
        f"request body exceeds the limit of {limit_bytes} bytes (proxy.max_body_bytes)",
        "RequestEntityTooLargeError",
        headers=((b"connection", b"close"),),
    )


def unavailable(message: str, retry_after_s: int) -> ProxyError:
    return ProxyError(
        503,
        message,
        "ServiceUnavailableError",
        headers=((b"retry-after", str(retry_after_s).encode()),),
    )


def bad_gateway(message: str) -> ProxyError:
    return ProxyError(502, message, "BadGatewayError")
