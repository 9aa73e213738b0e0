"""``/api/v1/robots``: the robot ids on the bus (liveliness tokens) and the health of their services."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, status

from services.mission import errors
from services.mission.bridge import STACK_SERVICES, Bridge
from services.mission.deps import BridgeDep
from services.mission.routers.common import ApiError, error_responses
from services.mission.schemas import RobotPublic, RobotsPublic, ServicePublic

router = APIRouter(prefix="/robots", tags=["robots"])


def robot_public(bridge: Bridge, robot_id: str) -> RobotPublic:
    alive = bridge.alive.services(robot_id)
    names = [*STACK_SERVICES, *sorted(alive - set(STACK_SERVICES))]
    own = robot_id == bridge.robot_id
    services = [
        ServicePublic(name=n, alive=n in alive, last_message_age_s=bridge.stream_age_s(n) if own else None)
        for n in names
    ]
    missing = [n for n in STACK_SERVICES if n not in alive]
    return RobotPublic(robot_id=robot_id, services=services, healthy=not missing, missing=missing)


@router.get("", summary="Robots present on the bus")
def list_robots(bridge: BridgeDep) -> RobotsPublic:
    data = [robot_public(bridge, r) for r in sorted(bridge.alive.robots())]
    return RobotsPublic(data=data, count=len(data))


@router.get("/{robot_id}", responses=error_responses(404), summary="One robot's services")
def get_robot(robot_id: Annotated[str, Path(min_length=1, max_length=64)], bridge: BridgeDep) -> RobotPublic:
    if robot_id not in bridge.alive.robots():
        raise ApiError(status.HTTP_404_NOT_FOUND, errors.ROBOT_NOT_FOUND, f"no robot {robot_id!r} on the bus")
    return robot_public(bridge, robot_id)
