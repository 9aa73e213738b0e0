"""HTTP errors of the API and the mapping of the bridge's failures to them, shared by the routers.

Every error body is ``{"detail": ..., "message": ...}``: ``detail`` is stable (a code from
:mod:`services.mission.errors`, or FastAPI's list of field errors for a 422), ``message`` says in words
what exactly was wrong.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

from fastapi import HTTPException, status

from services.mission import errors

_STATUS = {
    errors.NotFound: status.HTTP_404_NOT_FOUND,
    errors.Conflict: status.HTTP_409_CONFLICT,
    errors.Unavailable: status.HTTP_503_SERVICE_UNAVAILABLE,
}
_DESCRIPTIONS = {
    401: "missing bearer token",
    403: "wrong bearer token",
    404: "no such resource",
    409: "not possible in the robot's current state",
    422: "invalid request: `message` says what is wrong",
    503: "a service the request needs is not on the bus",
}


class ApiError(HTTPException):
    """An ``HTTPException`` that also carries a readable ``message``."""

    def __init__(
        self, status_code: int, detail: Any, message: str, headers: Mapping[str, str] | None = None
    ) -> None:
        super().__init__(status_code=status_code, detail=detail, headers=dict(headers) if headers else None)
        self.message = message


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries for the error codes a route can answer."""
    return {code: {"description": _DESCRIPTIONS[code]} for code in codes}


@contextmanager
def http_errors() -> Iterator[None]:
    """Turn a :class:`~services.mission.errors.MissionServiceError` raised in the block into an ApiError."""
    try:
        yield
    except errors.Invalid as exc:
        raise ApiError(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            [{"loc": list(exc.loc), "msg": str(exc), "type": exc.kind}],
            f"{'.'.join(str(p) for p in exc.loc)}: {exc}",
        ) from exc
    except errors.MissionServiceError as exc:
        code = next((c for t, c in _STATUS.items() if isinstance(exc, t)), status.HTTP_400_BAD_REQUEST)
        raise ApiError(code, exc.detail, str(exc)) from exc
