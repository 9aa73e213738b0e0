"""``/api/v1/supervisor``: the supervisor's mode and safety variables, its transition log, acknowledge."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, Query, Response, status

from services.mission import errors
from services.mission.deps import BridgeDep, TokenDep
from services.mission.public import mission_public, supervisor_public, transition_public
from services.mission.routers.common import ApiError, error_responses, http_errors
from services.mission.schemas import AcknowledgeRequest, ControlResult, SupervisorPublic, TransitionsPublic

router = APIRouter(prefix="/supervisor", tags=["supervisor"])
CONTROL_WAIT_S = 2.0


@router.get("", responses=error_responses(503), summary="Mode, reason, rho, E, O and the active goal")
def get_supervisor(bridge: BridgeDep) -> SupervisorPublic:
    state = supervisor_public(bridge)
    if state is None:
        raise ApiError(
            status.HTTP_503_SERVICE_UNAVAILABLE,
            errors.SUPERVISOR_STATE_UNKNOWN,
            f"no supervisor state of robot {bridge.robot_id} received yet",
        )
    return state


@router.get("/transitions", summary="The transition log, newest first")
def list_transitions(
    bridge: BridgeDep,
    mission_id: Annotated[str | None, Query(min_length=1, max_length=64)] = None,
    after_id: Annotated[int, Query(ge=0, le=2**62, description="only transitions with a larger id")] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> TransitionsPublic:
    rows = bridge.db.list_transitions(bridge.robot_id, mission_id, after_id, limit)
    total = bridge.db.count_transitions(bridge.robot_id, mission_id)
    return TransitionsPublic(data=[transition_public(t) for t in rows], count=total)


@router.post(
    "/acknowledge",
    responses={
        202: {"description": "sent; the supervisor has not answered yet"},
        **error_responses(401, 403, 404, 409),
    },
    summary="Acknowledge a latched, stopped robot: the mission resumes at the goal after the aborted one",
)
def acknowledge(
    bridge: BridgeDep,
    _: TokenDep,
    response: Response,
    body: Annotated[AcknowledgeRequest | None, Body()] = None,
) -> ControlResult:
    with http_errors():
        m, mark = bridge.acknowledge(body.mission_id if body else None)
    answer = bridge.wait_transition(
        mark, m.id, frozenset({"acknowledged", "acknowledge_rejected"}), CONTROL_WAIT_S
    )
    if answer is not None and answer.reason == "acknowledge_rejected":
        raise ApiError(status.HTTP_409_CONFLICT, errors.ACKNOWLEDGE_REJECTED, answer.detail)
    if answer is None:
        response.status_code = status.HTTP_202_ACCEPTED
    return ControlResult(
        mission_id=m.id,
        op="acknowledge",
        outcome="accepted" if answer is not None else "pending",
        mission=mission_public(bridge.mission(m.id)),
    )
