"""Every Zenoh key expression of the bus contract, in one place (BRIEF section 3).

Keys are ``goalreach/<robot_id>/<topic>``; liveliness tokens are ``goalreach/<robot_id>/alive/<service>``.
A fleet is many robot ids on one Zenoh network, so nothing here assumes a single robot.
"""

from __future__ import annotations

import re
from enum import StrEnum

PREFIX = "goalreach"
_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


class Topic(StrEnum):
    """Bus topics. The message model of each is in :data:`shared.messages.TOPIC_MODELS`."""

    WHEEL_STATE = "wheel_state"  # robot -> actuator: measured wheel speeds, 100 Hz
    CLOCK = "clock"  # robot -> supervisor, experiments: robot time, once per camera frame (20 Hz)
    WHEEL_CMD = "wheel_cmd"  # actuator -> robot: drive commands + telemetry, 100 Hz
    TRUTH = "truth"  # robot -> localization stand-in, experiments: ground-truth pose, 20 Hz
    STEREO = "stereo"  # robot -> localization: stereo frames (raw bytes), 20 Hz
    CAMERA_PREVIEW = "camera_preview"  # camera -> mission: the left image as a small PNG, 1 Hz wall
    POSE = "pose"  # localization -> planner, supervisor: estimated planar pose, 20 Hz
    REFERENCE = "reference"  # planner -> supervisor: (v, omega) reference + diagnostics, 20 Hz
    COMMAND = "command"  # supervisor -> actuator: gated (v, omega, E, O), 20 Hz
    MISSION_GOAL = "mission_goal"  # mission -> supervisor: a goal sequence to execute
    MISSION_CONTROL = "mission_control"  # mission -> supervisor: cancel / acknowledge
    ACTIVE_GOAL = "active_goal"  # supervisor -> planner: the goal currently pursued
    SUPERVISOR = "supervisor"  # supervisor -> all: mode, reason, rho, E, O, progress, 20 Hz
    TRANSITION = "transition"  # supervisor -> mission: one message per mode change, with reason
    GOAL_EVENT = "goal_event"  # planner -> supervisor, mission: goal reached and at rest
    FAULT = "fault"  # mission / experiments -> robot, localization: fault injection
    FAULT_EVENT = "fault_event"  # robot, localization -> mission: a fault was applied or cleared
    TELEMETRY = "telemetry"  # actuator -> mission: 20 Hz tracking summary for dashboards


def check_id(name: str, what: str) -> str:
    """Validate a robot id or service name so it cannot break a key expression."""
    if not _ID_RE.match(name):
        raise ValueError(f"{what} {name!r} must be 1-64 characters of letters, digits, '_' or '-'")
    return name


def key(robot_id: str, topic: Topic | str) -> str:
    """The key expression of ``topic`` for robot ``robot_id``."""
    return f"{PREFIX}/{check_id(robot_id, 'robot id')}/{Topic(topic).value}"


def alive_key(robot_id: str, service: str) -> str:
    """The liveliness token a service holds while it runs."""
    return f"{PREFIX}/{check_id(robot_id, 'robot id')}/alive/{check_id(service, 'service name')}"


def alive_pattern(robot_id: str = "*") -> str:
    """Pattern matching the liveliness tokens of one robot (or of every robot with ``*``)."""
    rid = robot_id if robot_id == "*" else check_id(robot_id, "robot id")
    return f"{PREFIX}/{rid}/alive/*"


def heartbeat_key(robot_id: str, service: str) -> str:
    """Where a service beats over a lossy link (shared/lossy.py). Not its token's key: a session that
    declared the token maps that key to a number, and a put on it would go out on the (maybe lost) map."""
    return f"{PREFIX}/{check_id(robot_id, 'robot id')}/heartbeat/{check_id(service, 'service name')}"


def heartbeat_pattern(robot_id: str = "*") -> str:
    """Pattern matching the heartbeats of one robot (or of every robot with ``*``)."""
    rid = robot_id if robot_id == "*" else check_id(robot_id, "robot id")
    return f"{PREFIX}/{rid}/heartbeat/*"


def parse_key(key_expr: str) -> tuple[str, str]:
    """Split ``goalreach/<robot_id>/<rest>`` into ``(robot_id, rest)``."""
    parts = key_expr.split("/", 2)
    if len(parts) != 3 or parts[0] != PREFIX:
        raise ValueError(f"not a goalreach key: {key_expr!r}")
    return parts[1], parts[2]


def parse_alive_key(key_expr: str, kind: str = "alive") -> tuple[str, str]:
    """Split a liveliness key (or with ``kind="heartbeat"`` a heartbeat key) into ``(robot_id, service)``."""
    robot_id, rest = parse_key(key_expr)
    found, _, service = rest.partition("/")
    if found != kind or not service:
        raise ValueError(f"not a {'liveliness' if kind == 'alive' else kind} key: {key_expr!r}")
    return robot_id, service
