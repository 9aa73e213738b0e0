"""The HTTP edge of the mission service: bearer-token check and request-body size limit, before any parsing.

FastAPI reads and parses a request body before it resolves the route's dependencies, so the token check of
:data:`services.mission.deps.TokenDep` alone would let anyone on the network make the service read and
parse a body of any size. :class:`RequestGuard` is a pure ASGI middleware in front of the app that

1. answers 413 ``body_too_large`` at once when ``Content-Length`` exceeds ``GOALREACH_HTTP_MAX_BODY_BYTES``
   (the body is never read; the connection is closed so the rest is not read either);
2. answers 401 ``missing_token`` / 403 ``invalid_token`` to a request that changes something (any method but
   GET, HEAD, OPTIONS under ``/api/v1``) without the right bearer token, before the body is read;
3. counts the bytes of a body without (or with a lying) ``Content-Length``, chunked for instance, as the
   app reads it, and answers 413 as soon as they pass the limit, without reading the rest.

:func:`bearer_check` is the one token comparison; the dependency and the WebSocket use it too.
"""

from __future__ import annotations

import hmac
import json
import logging
from dataclasses import dataclass
from enum import Enum

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from services.mission import errors
from services.mission.routers.common import ApiError

log = logging.getLogger(__name__)
READ_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


class TokenCheck(Enum):
    OK = "ok"
    MISSING = "missing"
    WRONG = "wrong"


def bearer_check(authorization: str | None, expected: str) -> TokenCheck:
    """Compare ``Authorization: Bearer <token>`` with ``expected`` in constant time.

    Another scheme (``Basic ...``) or an empty token counts as missing, as FastAPI's ``HTTPBearer`` has it.
    """
    if not authorization:
        return TokenCheck.MISSING
    scheme, _, token = authorization.strip().partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token:
        return TokenCheck.MISSING
    if not hmac.compare_digest(token.encode(), expected.encode()):
        return TokenCheck.WRONG
    return TokenCheck.OK


MISSING_TOKEN_MESSAGE = "this endpoint needs the header 'Authorization: Bearer <GOALREACH_API_TOKEN>'"
INVALID_TOKEN_MESSAGE = "the bearer token is not this service's"


@dataclass
class GuardCounters:
    """What the guard refused since the start (``GET /api/v1/health`` reports them)."""

    body_too_large: int = 0
    bad_token: int = 0


class BodyTooLarge(ApiError):
    """The body read so far passed the limit (raised from the wrapped ``receive``).

    An ``HTTPException``: FastAPI turns any other exception raised while it reads a body into a 400, and
    lets this one through to the app's handler, which answers 413. The connection is then closed, so the
    rest of the body is never read.
    """

    def __init__(self, max_body_bytes: int) -> None:
        message = too_large_message(max_body_bytes)
        super().__init__(413, errors.BODY_TOO_LARGE, message, {"Connection": "close"})


def too_large_message(max_body_bytes: int) -> str:
    return f"the request body is larger than {max_body_bytes} bytes (GOALREACH_HTTP_MAX_BODY_BYTES)"


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", ()):
        if key.lower() == name:
            return bytes(value).decode("latin-1")
    return None


class RequestGuard:
    """ASGI middleware: the body size limit and the token check of mutating requests (module docstring)."""

    def __init__(
        self, app: ASGIApp, *, max_body_bytes: int, token: str, api_prefix: str, counters: GuardCounters
    ) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self._token = token
        self._api_prefix = api_prefix
        self.counters = counters

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = _header(scope, b"content-length")
        if length is not None:
            try:
                declared = int(length)
            except ValueError:
                declared = -1
            if declared < 0:
                await self._refuse(send, 400, "bad_content_length", "Content-Length is not a whole number")
                return
            if declared > self.max_body_bytes:
                self.counters.body_too_large += 1
                await self._refuse(send, 413, errors.BODY_TOO_LARGE, too_large_message(self.max_body_bytes))
                return
        if scope["method"] not in READ_METHODS and str(scope.get("path", "")).startswith(self._api_prefix):
            check = bearer_check(_header(scope, b"authorization"), self._token)
            if check is not TokenCheck.OK:
                self.counters.bad_token += 1
                if check is TokenCheck.MISSING:
                    challenge = [(b"www-authenticate", b"Bearer")]
                    await self._refuse(send, 401, errors.MISSING_TOKEN, MISSING_TOKEN_MESSAGE, challenge)
                else:
                    await self._refuse(send, 403, errors.INVALID_TOKEN, INVALID_TOKEN_MESSAGE)
                return
        await self._counted(scope, receive, send)

    async def _counted(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Run the app with a ``receive`` that stops at the limit, whatever Content-Length said."""
        seen = 0
        started = False

        async def limited_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_body_bytes:
                    self.counters.body_too_large += 1
                    raise BodyTooLarge(self.max_body_bytes)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except BodyTooLarge:
            # Raised where no exception handler runs (outside FastAPI's body parsing): answer here.
            if started:
                # Too late for a 413: the app answered before reading the whole body. Nothing more is read.
                log.warning("a request body passed the limit after the response had started")
                return
            await self._refuse(send, 413, errors.BODY_TOO_LARGE, too_large_message(self.max_body_bytes))

    @staticmethod
    async def _refuse(
        send: Send, status: int, detail: str, message: str, extra: list[tuple[bytes, bytes]] | None = None
    ) -> None:
        body = json.dumps({"detail": detail, "message": message}).encode()
        headers = [
            (b"content-type", b"application/json"),
            (b"content-length", str(len(body)).encode()),
            # The body was not read: closing the connection is the only way not to read it later.
            (b"connection", b"close"),
            *(extra or []),
        ]
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})
