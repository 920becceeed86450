"""The request guard: a pure ASGI middleware in front of every route.

In this order, before any route (or FastAPI's body parsing) runs:

1. **Authentication.** With API tokens configured every request but ``GET``/``HEAD``
   of ``/health`` and of the web page's own files (``/ui/``, ``/ui/static/…``,
   ``/ui/vendor/…``: no data) needs ``Authorization: Bearer <token>``; without one
   the answer is 401 for any method and path (existing or not), so neither the body,
   nor the routes, nor their allowed methods are revealed or read before the token
   is checked.
2. **Body size.** A JSON route's body is read here, up to ``max_body_bytes``, and
   replayed to the app: a larger one (by ``Content-Length`` at once, or as it arrives) is
   refused with 413 without being buffered. The upload route streams its multipart body
   to disk with its own limit (``max_upload_bytes``).
3. **HEAD and OPTIONS.** ``HEAD`` runs the ``GET`` route and sends its status and
   headers only (a stream is stopped after its headers). ``OPTIONS`` answers 204 with the
   path's ``Allow`` header (404 for an unknown path).

A client that disconnects mid-request (an upload cut off, an SSE reader gone) ends its
request quietly: nothing to answer and nothing to log.
"""

from __future__ import annotations

import hmac
import json
import logging
from collections.abc import Callable
from typing import Any

from starlette.requests import ClientDisconnect
from starlette.routing import Match

__all__ = ["RequestGuard"]

log = logging.getLogger("anatomap.service")

Scope = dict[str, Any]
Message = dict[str, Any]

_PUBLIC = frozenset({"/health", "/ui", "/ui/"})
#: The web page's own files (HTML, scripts, styles, the bundled plotly.js) are public,
#: so a browser without a token can load the page that asks for one; every route that
#: returns data — the REST API and ``/ui/api/...`` — needs the token.
_PUBLIC_PREFIXES = ("/ui/static/", "/ui/vendor/")
_METHODS = ("GET", "POST", "PUT", "PATCH", "DELETE")
#: Routes that read their own (streamed) body.
_STREAMED = frozenset({("POST", "/scenarios")})


class _HeadDone(Exception):
    """Raised from ``send`` once a HEAD response's headers are out."""


class _Disconnected(Exception):
    """The client went away while its body was being read."""


def _header(scope: Scope, name: bytes) -> bytes | None:
    for key, value in scope.get("headers", ()):
        if key.lower() == name:
            return bytes(value)
    return None


def _contains(exc: BaseException, kinds: tuple[type[BaseException], ...]) -> bool:
    if isinstance(exc, kinds):
        return True
    if isinstance(exc, BaseExceptionGroup):
        return all(_contains(e, kinds) for e in exc.exceptions)
    return False


class RequestGuard:
    """See the module docstring. ``tokens`` and the limits come from the settings."""

    def __init__(
        self,
        app: Any,
        *,
        tokens: tuple[str, ...],
        max_body_bytes: int,
        routes: Callable[[], list[Any]],
    ) -> None:
        self.app = app
        self.tokens = tuple(t.encode() for t in tokens)
        self.max_body_bytes = max_body_bytes
        self.routes = routes

    # ------------------------------------------------------------------ responses
    @staticmethod
    async def _respond(
        send: Any,
        status: int,
        detail: str | None,
        error: str = "",
        headers: list[tuple[bytes, bytes]] | None = None,
        head: bool = False,
    ) -> None:
        body = b""
        out = list(headers or [])
        if detail is not None:
            body = json.dumps({"detail": detail, "error": error}).encode()
            out.append((b"content-type", b"application/json"))
        out.append((b"content-length", str(len(body)).encode()))
        await send({"type": "http.response.start", "status": status, "headers": out})
        await send({"type": "http.response.body", "body": b"" if head else body})

    def _authorized(self, scope: Scope) -> bool:
        if not self.tokens:
            return True
        raw = _header(scope, b"authorization") or b""
        scheme, _, credentials = raw.partition(b" ")
        given = credentials.strip() if scheme.lower() == b"bearer" else b""
        ok = False
        for token in self.tokens:  # every token compared: timing reveals nothing
            ok |= hmac.compare_digest(given, token)
        return ok and bool(given)

    def _allowed(self, scope: Scope) -> set[str] | None:
        """Methods the routes accept at this path (None: no route has it): each method
        is tried against the routes (a full match accepts it, a partial one only has
        the path)."""
        methods: set[str] = set()
        found = False
        routes = self.routes()
        for method in _METHODS:
            probe = {**scope, "method": method}
            for route in routes:
                match, _ = route.matches(probe)
                if match == Match.FULL:
                    methods.add(method)
                    found = True
                    break
                found = found or match != Match.NONE
        if not found:
            return None
        if "GET" in methods:
            methods.add("HEAD")
        return methods | {"OPTIONS"}

    # ------------------------------------------------------------------ ASGI
    async def __call__(self, scope: Scope, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        method = str(scope.get("method", "GET")).upper()
        path = str(scope.get("path", ""))
        head = method == "HEAD"
        public = method in ("GET", "HEAD") and (
            path in _PUBLIC or path.startswith(_PUBLIC_PREFIXES)
        )
        if not public and not self._authorized(scope):
            await self._respond(
                send,
                401,
                "a valid bearer token is required (Authorization: Bearer <token>)",
                "Unauthorized",
                [(b"www-authenticate", b"Bearer")],
                head=head,
            )
            return
        if method == "OPTIONS":
            allowed = self._allowed(scope)
            if allowed is None:
                await self._respond(send, 404, "Not Found", "NotFound")
                return
            allow = ", ".join(sorted(allowed)).encode()
            await self._respond(send, 204, None, headers=[(b"allow", allow)])
            return
        try:
            if head:
                await self._head(scope, receive, send)
            elif (method, path.rstrip("/") or "/") in _STREAMED:
                await self.app(scope, receive, send)
            else:
                await self._buffered(scope, receive, send)
        except BaseException as exc:
            if _contains(exc, (ClientDisconnect, _Disconnected, _HeadDone)):
                return  # the client is gone (or a HEAD is complete): nothing to answer
            raise

    async def _buffered(self, scope: Scope, receive: Any, send: Any) -> None:
        limit = self.max_body_bytes
        length = _header(scope, b"content-length")
        if length is not None:
            text = length.decode("latin-1").strip()
            if not (text.isascii() and text.isdigit()):
                await self._respond(send, 400, "invalid Content-Length header", "BadRequest")
                return
            if int(text) > limit:
                await self._too_large(send, limit)
                return
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                raise _Disconnected()
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                await self._too_large(send, limit)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return dict(await receive())

        await self.app(scope, replay, send)

    async def _too_large(self, send: Any, limit: int) -> None:
        await self._respond(
            send,
            413,
            f"request body exceeds the limit of {limit} bytes (ANATOMAP_MAX_BODY_BYTES)",
            "BodyTooLarge",
        )

    async def _head(self, scope: Scope, receive: Any, send: Any) -> None:
        started = False

        async def head_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
                await send(message)
                await send({"type": "http.response.body", "body": b"", "more_body": False})
                raise _HeadDone()
            if not started:
                await send(message)

        await self._buffered({**scope, "method": "GET"}, receive, head_send)
