"""Small ASGI helpers for middlewares that answer before the application runs."""

from __future__ import annotations

from starlette.types import Receive, Send

from geoservice import jsonio

# A refused request body is read (and dropped) up to this many bytes before the answer is sent: a
# client sends its whole request before it reads the answer, and the server cannot read the body
# once it has answered.
DRAIN_LIMIT = 64 * 1024 * 1024


async def send_json_error(send: Send, status: int, detail: str, headers: dict[str, str] | None = None) -> None:
    body = jsonio.dumps({"detail": detail}).encode()
    raw = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    raw += [(k.lower().encode(), v.encode()) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": raw})
    await send({"type": "http.response.body", "body": body})


async def drain(receive: Receive, limit: int = DRAIN_LIMIT) -> None:
    """Read and drop what is left of the request body, at most ``limit`` bytes."""
    seen = 0
    while seen <= limit:
        message = await receive()
        if message["type"] != "http.request":
            return
        seen += len(message.get("body", b""))
        if not message.get("more_body", False):
            return
