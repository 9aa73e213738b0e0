"""The mission service's view of one robot on the bus: subscriptions, the latest message of each stream, the
trail, the camera preview and liveliness; read-only for everyone but its own worker.

:class:`BusView` owns the Zenoh side. Callbacks only push into a
:class:`~services.mission.inbox.BoundedInbox` (bounded, with per-topic drop counters); one worker thread
drains it a batch at a time (each event or supervisor state wakes it, streams wait for the next batch, at
most :data:`WAIT_S`) and hands each message, under the service's one lock, to the use cases
(:class:`services.mission.bridge.Bridge`, which follows the missions and persists them) before recording it
as the stream's latest value here; every 0.1 wall s it also calls their periodic work. The queries below
(latest values, robot time, the supervisor's state and circle, stream ages) are what the routes and the
live stream read; nothing here writes to the database or publishes.

Arrival order is the order of one topic's messages (Zenoh keeps a publisher's samples in order and the bus
drops a replayed or older sequence number); two topics may cross on the way, which the mission state
machine allows for (services/mission/core.py ``apply_state``).
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from services.mission.inbox import BoundedInbox
from services.mission.settings import MissionSettings
from shared.bus import AliveSet, Bus, Received
from shared.keys import Topic
from shared.messages import Pose, SupervisorState
from shared.rawbus import subscribe_raw

log = logging.getLogger(__name__)

# Which stream shows that a service of our robot is not only alive but producing.
STREAM_OF = {
    "localization": Topic.POSE,
    "planner": Topic.REFERENCE,
    "supervisor": Topic.SUPERVISOR,
    "actuator": Topic.TELEMETRY,
}
# The topics the view subscribes to (the camera preview comes raw, as a PNG).
FOLLOWED = (
    Topic.SUPERVISOR,
    Topic.TRANSITION,
    Topic.GOAL_EVENT,
    Topic.FAULT_EVENT,
    Topic.POSE,
    Topic.REFERENCE,
    Topic.COMMAND,
    Topic.TELEMETRY,
)
STATE_FRESH_S = 2.0  # wall s a supervisor state counts as current
TRAIL_MIN_STEP_M = 0.02
TICK_S = 0.1  # wall s between two calls of the use cases' periodic work
# Wall s the worker waits for a message that wakes it (services/mission/inbox.py); what came meanwhile waits
# this long at most: one frame period of the streams (20 Hz), while the supervisor's states wake it sooner.
WAIT_S = 0.05
# A 320 x 240 grey PNG of the rendered field is 40-80 KB; anything much larger is not a preview.
MAX_PREVIEW_BYTES = 256 * 1024
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@dataclass(frozen=True)
class Latest:
    """The latest value of a stream and when (wall, monotonic) it arrived."""

    msg: object
    wall: float


def decode_png(payload: bytes) -> bytes:
    """A camera preview as it arrived, if it is a PNG (the dashboard shows it as such; nothing decodes it)."""
    if not payload.startswith(PNG_SIGNATURE):
        raise ValueError("camera preview is not a PNG image")
    return payload


class BusView:
    """One robot's streams as the mission service sees them (``lock``: the service's one lock, shared with
    the use cases; ``clock``: wall seconds, monotonic)."""

    def __init__(
        self,
        bus: Bus,
        settings: MissionSettings,
        robot_id: str,
        lock: threading.Condition,
        clock: Callable[[], float],
        alive: AliveSet | None = None,
    ) -> None:
        self.bus = bus
        self.robot_id = robot_id
        self.clock = clock
        self._lock = lock
        self._watch_alive = alive is None
        self.alive = alive if alive is not None else AliveSet()
        self._inbox = BoundedInbox(settings.inbox_max)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._latest: dict[Topic, Latest] = {}
        self._trail: deque[tuple[float, float, float]] = deque(maxlen=settings.trail_points)
        self._frame_seq = 0
        self.preview: tuple[bytes, float] | None = None  # the camera's last PNG and when it came (wall)

    # -- lifetime ----------------------------------------------------------------------------------

    def start(self, handle: Callable[[Received], None], tick: Callable[[], None]) -> None:
        """Subscribe, declare the service alive and start the worker: ``handle`` for each message (it must
        record it here, :meth:`record`), ``tick`` every :data:`TICK_S`."""
        for topic in FOLLOWED:
            self.bus.subscribe(topic, self._inbox.push)
        subscribe_raw(
            self.bus, Topic.CAMERA_PREVIEW, self._on_preview, decode=decode_png, max_bytes=MAX_PREVIEW_BYTES
        )
        if self._watch_alive:
            self.bus.watch_alive(self.alive.update, robot_id="*")
        self.bus.declare_alive()
        self._thread = threading.Thread(
            target=self._run, args=(handle, tick), name=f"mission-bridge-{self.robot_id}", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def _run(self, handle: Callable[[Received], None], tick: Callable[[], None]) -> None:
        next_tick = self.clock()
        while not self._stop.is_set():
            for item in self._inbox.drain(WAIT_S):
                try:
                    handle(item)
                except Exception:
                    # One bad message must not end the worker; the service keeps following the bus.
                    log.exception("failed to handle %s from %s", item.topic.value, item.robot_id)
            now = self.clock()
            if now >= next_tick:
                next_tick = now + TICK_S
                tick()

    def _on_preview(self, robot_id: str, png: bytes) -> None:
        """The camera's latest small image (a Zenoh thread: one reference swap, no lock needed)."""
        self.preview = (png, self.clock())

    # -- the worker's writes (the caller holds the lock) -------------------------------------------

    def record(self, topic: Topic, msg: object, now: float) -> None:
        """``msg`` is now the latest of its stream; a valid pose extends the trail."""
        if isinstance(msg, Pose) and msg.valid:
            if self._trail and msg.stamp_s < self._trail[-1][0] - 1.0:
                # Robot time went back: a new robot process, a new trajectory.
                self._trail.clear()
            last = self._trail[-1] if self._trail else None
            if last is None or math.hypot(msg.x_m - last[1], msg.y_m - last[2]) >= TRAIL_MIN_STEP_M:
                self._trail.append((msg.stamp_s, msg.x_m, msg.y_m))
        self._latest[topic] = Latest(msg, now)

    # -- queries -----------------------------------------------------------------------------------

    def latest(self, topic: Topic) -> Latest | None:
        with self._lock:
            return self._latest.get(topic)

    def known(self, topic: Topic, t_s: float, within_s: float) -> object | None:
        """The latest message of ``topic`` if its stamp is within ``within_s`` of robot time ``t_s``."""
        latest = self._latest.get(topic)
        if latest is None:
            return None
        stamp: float = getattr(latest.msg, "stamp_s", float("-inf"))
        return latest.msg if abs(stamp - t_s) <= within_s else None

    def pose(self) -> Pose | None:
        latest = self._latest.get(Topic.POSE)
        return latest.msg if latest is not None and isinstance(latest.msg, Pose) else None

    def supervisor_state(self) -> tuple[SupervisorState, float] | None:
        """The latest supervisor state and its age in wall seconds."""
        with self._lock:
            latest = self._latest.get(Topic.SUPERVISOR)
            if latest is None or not isinstance(latest.msg, SupervisorState):
                return None
            return latest.msg, self.clock() - latest.wall

    def fresh_state(self) -> SupervisorState | None:
        """The latest supervisor state if it is at most :data:`STATE_FRESH_S` wall s old."""
        latest = self._latest.get(Topic.SUPERVISOR)
        if latest is None or self.clock() - latest.wall > STATE_FRESH_S:
            return None
        return latest.msg if isinstance(latest.msg, SupervisorState) else None

    def safety_circle(self) -> tuple[float, float, float] | None:
        """Centre (x, y) and radius O of the current segment's safety circle, as the supervisor has it."""
        with self._lock:
            latest = self._latest.get(Topic.SUPERVISOR)
            if latest is None:
                return None
            s = latest.msg
            assert isinstance(s, SupervisorState)
            if not s.mission_id:
                return None
            return s.circle_x_m, s.circle_y_m, s.O_m

    def robot_time_s(self) -> float | None:
        """Robot time from the latest pose (the robot's clock as seen here), else the supervisor's."""
        with self._lock:
            for topic in (Topic.POSE, Topic.SUPERVISOR):
                latest = self._latest.get(topic)
                if latest is not None:
                    stamp: float = getattr(latest.msg, "stamp_s", 0.0)
                    return stamp
            return None

    def trail(self) -> list[tuple[float, float, float]]:
        with self._lock:
            return list(self._trail)

    def stream_age_s(self, service: str) -> float | None:
        topic = STREAM_OF.get(service)
        with self._lock:
            latest = self._latest.get(topic) if topic is not None else None
            return self.clock() - latest.wall if latest is not None else None

    def inbox_counters(self) -> dict[str, int]:
        """The inbox's depth, high-water mark and messages dropped per topic since the start."""
        return self._inbox.counters()

    def next_frame_seq(self) -> int:
        with self._lock:
            self._frame_seq += 1
            return self._frame_seq
