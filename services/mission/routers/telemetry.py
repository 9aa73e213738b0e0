"""``/api/v1/telemetry``: the latest frame, the trajectory so far, and the live WebSocket stream.

The WebSocket sends one :class:`~services.mission.schemas.TelemetryFrame` as JSON every 1/hz wall seconds
(``hz`` from 10 to 50, default ``GOALREACH_TELEMETRY_HZ``), whatever the robot clock does: in lockstep or
at a speed-up the frames carry the newest data, so the dashboard behaves the same in every clock mode.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Annotated

from fastapi import APIRouter, Query, WebSocket, WebSocketDisconnect

from services.mission.bridge import Bridge
from services.mission.deps import BridgeDep
from services.mission.public import supervisor_public
from services.mission.schemas import PosePublic, SpeedPublic, TelemetryFrame, TrailPublic, TransitionBrief
from shared.keys import Topic
from shared.messages import Command, Pose, Reference, Telemetry

router = APIRouter(prefix="/telemetry", tags=["telemetry"])
log = logging.getLogger(__name__)


def telemetry_frame(bridge: Bridge) -> TelemetryFrame:
    pose = bridge.latest(Topic.POSE)
    ref = bridge.latest(Topic.REFERENCE)
    cmd = bridge.latest(Topic.COMMAND)
    tel = bridge.latest(Topic.TELEMETRY)
    live = bridge.live_mission()
    p = pose.msg if pose is not None and isinstance(pose.msg, Pose) else None
    r = ref.msg if ref is not None and isinstance(ref.msg, Reference) else None
    c = cmd.msg if cmd is not None and isinstance(cmd.msg, Command) else None
    t = tel.msg if tel is not None and isinstance(tel.msg, Telemetry) else None
    sup = supervisor_public(bridge)
    return TelemetryFrame(
        seq=bridge.next_frame_seq(),
        wall_s=time.time(),
        robot_s=bridge.robot_time_s(),
        robot_id=bridge.robot_id,
        pose=PosePublic(x=p.x_m, y=p.y_m, theta=p.theta_rad, valid=p.valid, stamp_s=p.stamp_s) if p else None,
        reference=SpeedPublic(v=r.v_mps, omega=r.omega_radps, stamp_s=r.stamp_s) if r else None,
        command=SpeedPublic(v=c.v_mps, omega=c.omega_radps, stamp_s=c.stamp_s) if c else None,
        measured=SpeedPublic(v=t.v_meas_mps, omega=t.omega_meas_radps, stamp_s=t.stamp_s) if t else None,
        wheel_speed_mps=list(t.wheel_speed_mps) if t else None,
        u=list(t.u) if t else None,
        supervisor=sup,
        mission_id=live.id if live is not None else (sup.mission_id or None if sup is not None else None),
        mission_state=live.state if live is not None else None,
        events_version=bridge.events_version,
        recent_transitions=[
            TransitionBrief(
                id=row_id,
                stamp_s=t.stamp_s,
                from_mode=t.from_mode,
                to_mode=t.to_mode,
                reason=t.reason,
                mission_id=t.mission_id,
            )
            for row_id, t in bridge.recent_transitions()
        ],
    )


@router.get("", summary="The latest telemetry frame")
def latest_frame(bridge: BridgeDep) -> TelemetryFrame:
    return telemetry_frame(bridge)


@router.get("/trail", summary="The estimated trajectory so far (downsampled)")
def trail(bridge: BridgeDep) -> TrailPublic:
    return TrailPublic(points=[[t, x, y] for t, x, y in bridge.trail()])


@router.websocket("/ws")
async def telemetry_ws(
    websocket: WebSocket, hz: Annotated[float | None, Query(ge=10.0, le=50.0)] = None
) -> None:
    bridge: Bridge = websocket.app.state.bridge
    period_s = 1.0 / (hz or websocket.app.state.settings.telemetry_hz)
    await websocket.accept()
    next_at = time.monotonic()
    try:
        while True:
            await websocket.send_text(telemetry_frame(bridge).model_dump_json())
            # Absolute schedule: the rate does not drift with the time each frame takes to build.
            next_at += period_s
            delay = next_at - time.monotonic()
            if delay < -period_s:
                next_at = time.monotonic()
            await asyncio.sleep(max(0.0, delay))
    except (WebSocketDisconnect, RuntimeError, OSError):
        # The client went away (RuntimeError: a send after the close handshake started; OSError:
        # uvicorn's ClientDisconnected).
        log.debug("telemetry client disconnected")
