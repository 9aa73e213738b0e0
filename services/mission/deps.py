"""FastAPI dependencies of the mission service, as ``Annotated`` aliases the routes declare.

The settings and the bridge are built once in ``main`` (or by a test) and handed to
:func:`services.mission.app.create_app`, which keeps them on ``app.state``; nothing here reads the
environment. Authentication: every mutating endpoint declares :data:`TokenDep`, which wants
``Authorization: Bearer <GOALREACH_API_TOKEN>``: a missing token is 401, a wrong one 403. The same check
runs earlier in :class:`services.mission.guard.RequestGuard`, before the body is read; the dependency stays
so that the OpenAPI schema shows the security scheme and a route never depends on the middleware alone.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from services.mission import errors
from services.mission.bridge import Bridge
from services.mission.guard import INVALID_TOKEN_MESSAGE, MISSING_TOKEN_MESSAGE, TokenCheck, bearer_check
from services.mission.routers.common import ApiError
from services.mission.settings import MissionSettings

_bearer = HTTPBearer(auto_error=False, description="GOALREACH_API_TOKEN of the mission service")


def get_settings(request: Request) -> MissionSettings:
    settings: MissionSettings = request.app.state.settings
    return settings


def get_bridge(request: Request) -> Bridge:
    bridge: Bridge = request.app.state.bridge
    return bridge


SettingsDep = Annotated[MissionSettings, Depends(get_settings)]
BridgeDep = Annotated[Bridge, Depends(get_bridge)]


def require_token(
    settings: SettingsDep, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
) -> None:
    header = f"Bearer {credentials.credentials}" if credentials is not None else None
    check = bearer_check(header, settings.api_token.get_secret_value())
    if check is TokenCheck.MISSING:
        raise ApiError(
            status.HTTP_401_UNAUTHORIZED,
            errors.MISSING_TOKEN,
            MISSING_TOKEN_MESSAGE,
            headers={"WWW-Authenticate": "Bearer"},
        )
    if check is TokenCheck.WRONG:
        raise ApiError(status.HTTP_403_FORBIDDEN, errors.INVALID_TOKEN, INVALID_TOKEN_MESSAGE)


TokenDep = Annotated[None, Depends(require_token)]
