"""``Server-Timing: app;dur=<ms>`` on every response: time from request to response start.

A pure ASGI middleware (no body buffering, streaming responses untouched), so clients and
the load benchmark can tell server time from network and client time.
"""

from __future__ import annotations

import time
from typing import Any

__all__ = ["ServerTiming"]

Scope = dict[str, Any]


class ServerTiming:
    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()

        async def timed_send(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                ms = (time.perf_counter() - start) * 1e3
                headers = list(message.get("headers", []))
                headers.append((b"server-timing", f"app;dur={ms:.2f}".encode()))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, timed_send)
