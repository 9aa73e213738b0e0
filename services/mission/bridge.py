"""The mission service's use cases for one robot: create, cancel, hold, acknowledge, inject faults, follow
each mission from the supervisor's messages and persist it; and the queries the routes make.

The bus side is :class:`services.mission.view.BusView` (subscriptions, latest values, trail, liveliness),
which hands every message to :meth:`Bridge.handle` on its worker thread. Routes call the methods here for
anything that acts or reads the database, and read live values from ``bridge.view`` (read-only); none
touches the database or the bus itself.

Contract
--------
| key | direction | model | what for |
|---|---|---|---|
| goalreach/<id>/supervisor | in | SupervisorState | mode badge, mission reconciliation, robot time |
| goalreach/<id>/transition | in | Transition | the transition log; mission state changes |
| goalreach/<id>/goal_event | in | GoalEvent | goal results (reached: planner, aborted: supervisor) |
| goalreach/<id>/fault_event | in | FaultEvent | what became of injected faults |
| goalreach/<id>/pose | in | Pose | trajectory, safety circle start |
| goalreach/<id>/reference | in | Reference | planner (v, omega) for the dashboard |
| goalreach/<id>/command | in | Command | supervisor-gated (v, omega) |
| goalreach/<id>/telemetry | in | Telemetry | measured (v, omega), wheel speeds, drive commands |
| goalreach/*/alive/* | liveliness | | robots present and their services |
| goalreach/<id>/mission_goal | out | MissionGoal | one per mission (re-sent only while unanswered) |
| goalreach/<id>/mission_control | out | MissionControl | cancel, acknowledge, hold |
| goalreach/<id>/fault | out | Fault | injected faults |
| goalreach/<id>/alive/mission | token | | while running |

Mission history (issue 16): while a mission of this robot is live (not pending, not ended), the worker
takes one :class:`~services.mission.db.SampleRow` per :data:`HISTORY_PERIOD_S` of robot time from the
latest value of each stream, when the first supervisor state of each 0.1 s comes (it follows the frame's
pose, reference and command; while it is stale, the first pose, reference, command or telemetry). A stream
whose latest stamp is more than :data:`HISTORY_STALE_S` from the sample's is not known there (null).
Samples are committed in batches (:data:`HISTORY_BATCH`, or after :data:`HISTORY_FLUSH_S` wall s, and
before every read), so a crash loses at most about one robot second of history, never anything else.

The view's one worker thread applies the messages here (the mission state machine of
:mod:`services.mission.core`), which writes every change to SQLite before anything else can read it. HTTP
requests run on other threads and share one lock with the worker, so a request and an event never
interleave halfway. A new mission is committed to SQLite before it is published: once the API has answered
201, the mission survives a crash whatever happens on the bus (an unpublished one is re-sent, see
:meth:`Bridge.tick`).
"""

from __future__ import annotations

import logging
import math
import sqlite3
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from datetime import UTC, datetime
from typing import Any

from services.mission import errors
from services.mission.core import (
    AWAITING_REASONS,
    SAFE_SITE_INDEX,
    GoalRecord,
    GoalState,
    MissionRecord,
    MissionState,
    apply_goal_event,
    apply_state,
    apply_transition,
    settle,
)
from services.mission.db import Database, FaultRow, SampleRow, TransitionRow
from services.mission.schemas import (
    FaultCreate,
    MissionCreate,
    TriggerAfter,
    TriggerAtGoal,
    TriggerAtTime,
)
from services.mission.settings import MissionSettings
from services.mission.view import BusView
from shared.bus import AliveSet, Bus, Received
from shared.keys import Topic
from shared.messages import (
    CAMERA_FAULTS,
    POSE_FAULTS,
    WHEEL_FAULTS,
    Command,
    Fault,
    FaultEvent,
    FaultKind,
    FaultTrigger,
    GoalEvent,
    HoldCode,
    MissionControl,
    Mode,
    Pose,
    Reference,
    SupervisorState,
    Telemetry,
    Transition,
)

log = logging.getLogger(__name__)

STACK_SERVICES = ("robot", "localization", "planner", "actuator", "supervisor", "mission")
PENDING_RESEND_S = 3.0  # wall s without an answer from the supervisor before the MissionGoal is re-sent
PENDING_SENDS = 3  # sends before a silent supervisor fails the mission
REACTION_WINDOW_S = 120.0  # robot s after a fault in which supervisor transitions count as its reaction
HISTORY_PERIOD_S = 0.1  # robot s between two samples of a mission's history (10 Hz)
HISTORY_STALE_S = 0.5  # robot s: a stream's latest value further than this from a sample is not known there
HISTORY_BATCH = 10  # samples per commit (one robot second)
HISTORY_FLUSH_S = 1.0  # wall s a sample may wait for its commit
HISTORY_RESTART_S = 1.0  # robot time this far back: a new robot clock, sampling starts over
# The streams whose stamps drive the history's clock: the supervisor's state (published once the frame's
# pose, reference and command are all there, so a sample holds one frame), any other while it is stale.
HISTORY_CLOCKS = frozenset({Topic.POSE, Topic.REFERENCE, Topic.COMMAND, Topic.TELEMETRY, Topic.SUPERVISOR})


def check_mission_area(req: MissionCreate, area_m: float) -> None:
    """Raise :class:`~services.mission.errors.Invalid` for a goal or safe site outside the mission area.

    The area is abs(x), abs(y) <= ``area_m``.

    The bus accepts points up to 1e4 m; the mission area is smaller so that the robot, its pose estimate and
    the supervisor's brake and safe-return targets stay well inside what every message can carry, wherever
    the robot is when it has to brake.
    """
    points: list[tuple[tuple[str | int, ...], float, float]] = [
        (("body", "goals", i), g.x, g.y) for i, g in enumerate(req.goals)
    ]
    points.append((("body", "safe_site"), req.safe_site.x, req.safe_site.y))
    for loc, x, y in points:
        for axis, value in (("x", x), ("y", y)):
            if abs(value) > area_m:
                raise errors.Invalid(
                    f"{value:g} m is outside the mission area: abs({axis}) must be at most {area_m:g} m "
                    "(GOALREACH_MISSION_AREA_M)",
                    (*loc, axis),
                    errors.OUTSIDE_MISSION_AREA,
                )


def utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="microseconds")


class Bridge:
    """The mission service's use cases for one robot (``robot_id``, default ``settings.common.robot_id``).

    A fleet runs one bridge per robot over one session (:class:`services.mission.fleet.Fleet`); they share
    the database and one :class:`AliveSet`, which the fleet feeds from a single liveliness watch (a bridge
    given ``alive`` does not watch by itself).
    """

    def __init__(
        self,
        bus: Bus,
        db: Database,
        settings: MissionSettings,
        clock: Callable[[], float] = time.monotonic,
        *,
        robot_id: str | None = None,
        alive: AliveSet | None = None,
    ) -> None:
        self.bus = bus
        self.db = db
        self.settings = settings
        self.robot_id = robot_id or settings.common.robot_id
        self.clock = clock
        self.events_version = 0
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        # The bus side (subscriptions, latest values, trail, liveliness), on the same lock; its clock is
        # this one's, looked up at each call (tests replace it).
        self.view = BusView(bus, settings, self.robot_id, self._changed, lambda: self.clock(), alive)
        self.alive = self.view.alive
        self._missions: dict[str, MissionRecord] = {}
        self._recent: deque[tuple[int, Transition]] = deque(maxlen=200)
        self._samples: list[SampleRow] = []  # history samples not committed yet
        self._samples_wall: float | None = None  # when the oldest of them was taken (wall)
        self._sample_bucket: int | None = None  # the robot-time slot of the last sample
        self._brake_sampled = ""  # a completed mission whose brake after the end was sampled to rest
        self.history_dropped = 0  # samples a failed commit lost
        self._pub_goal = bus.publisher(Topic.MISSION_GOAL)
        self._pub_control = bus.publisher(Topic.MISSION_CONTROL)
        self._pub_fault = bus.publisher(Topic.FAULT)

    # -- lifetime ----------------------------------------------------------------------------------

    def start(self) -> None:
        """Load the missions still in progress, then follow the bus (:class:`BusView`)."""
        now = self.clock()
        for m in self.db.live_missions(self.robot_id):
            m.published_wall = now
            self._missions[m.id] = m
            log.info("resuming mission %s (%s)", m.id, m.state.value)
        self.view.start(self.handle, self.tick)

    def stop(self) -> None:
        self.view.stop()
        with self._lock:
            self._flush_samples()

    # -- inputs ------------------------------------------------------------------------------------

    def handle(self, item: Received) -> None:
        """Apply one bus message (the worker thread; tests may call it directly)."""
        msg = item.msg
        with self._changed:
            now = self.clock()
            if isinstance(msg, SupervisorState):
                self._on_state(msg, now)
            elif isinstance(msg, Transition):
                self._on_transition(msg)
            elif isinstance(msg, GoalEvent):
                self._on_goal_event(msg)
            elif isinstance(msg, FaultEvent):
                self._on_fault_event(msg)
            self.view.record(item.topic, msg, now)
            if item.topic == Topic.SUPERVISOR or (
                item.topic in HISTORY_CLOCKS and self._known(Topic.SUPERVISOR, msg.stamp_s) is None
            ):
                self._sample(msg.stamp_s, now)

    def _on_state(self, s: SupervisorState, now: float) -> None:
        live = self._live()
        if live is not None:
            pose = self.view.pose()
            xy = (pose.x_m, pose.y_m) if pose is not None else None
            if apply_state(live, s, now, xy):
                self._save(live)
                if live.state == MissionState.FAILED:
                    self._withdraw(live)

    def _on_transition(self, t: Transition) -> None:
        with self.db.transaction() as conn:
            row_id = self.db.add_transition(conn, self.robot_id, t, utc_now())
            live = self._live()
            for m in self._candidates(t.mission_id):
                if apply_transition(m, t, current=m is live):
                    self.db.save_mission(m, conn)
        self._recent.append((row_id, t))
        self._bump()

    def _on_goal_event(self, e: GoalEvent) -> None:
        m = self._missions.get(e.mission_id) or self.db.get_mission(e.mission_id)
        if m is not None and m.robot_id != self.robot_id:
            m = None  # a mission id of another robot: that robot's bridge records it, not this one
        with self.db.transaction() as conn:
            self.db.add_goal_event(conn, self.robot_id, e, utc_now())
            if m is not None and apply_goal_event(m, e):
                self.db.save_mission(m, conn)
        self._bump()

    def _on_fault_event(self, e: FaultEvent) -> None:
        if not self.db.fault_exists(e.fault_id):
            return  # someone else's fault (an experiment script): not ours to report
        with self.db.transaction() as conn:
            self.db.add_fault_event(conn, e.fault_id, e.service, e.action, e.stamp_s, utc_now())
        self._bump()

    def tick(self) -> None:
        """Periodic work: commit waiting history samples; settle ended missions; re-send or fail a mission
        the supervisor never answered."""
        with self._changed:
            now = self.clock()
            if self._samples_wall is not None and (
                now - self._samples_wall >= HISTORY_FLUSH_S or not self._live()
            ):
                self._flush_samples()
            pose = self.view.pose()
            for ended in [m for m in self._missions.values() if m.terminal and not m.settled]:
                if ended.ended_wall is None:
                    ended.ended_wall = now
                elif settle(ended, now, (pose.x_m, pose.y_m) if pose is not None else None):
                    self._save(ended)
            m = self._live()
            if m is None or m.state != MissionState.PENDING:
                return
            if self.clock() - m.published_wall < PENDING_RESEND_S:
                return
            s = self.view.fresh_state()
            if s is not None and s.mission_id == m.id:
                return  # the supervisor has it; the next state message moves it on
            if m.publish_count >= PENDING_SENDS:
                m.state, m.reason = MissionState.FAILED, "supervisor_no_response"
                m.detail = f"no answer to {m.publish_count} mission goals"
                self._save(m)
                self._withdraw(m)
                return
            m.publish_count += 1
            m.published_wall = self.clock()
            log.warning("no answer from the supervisor for mission %s: sending it again", m.id)
            self._pub_goal.put(m.to_mission_goal(self.view.robot_time_s() or 0.0))
            self._save(m)

    # -- requests (HTTP threads) -------------------------------------------------------------------

    def create_mission(self, req: MissionCreate) -> MissionRecord:
        """Store a mission with its faults, then hand it to the supervisor; or raise and store nothing."""
        check_mission_area(req, self.settings.mission_area_m)
        with self._changed:
            live = self._live()
            if live is not None:
                raise errors.Conflict(
                    f"mission {live.id} is {live.state.value}: cancel it (or let it finish) first",
                    errors.MISSION_IN_PROGRESS,
                )
            if not self.alive.is_alive(self.robot_id, "supervisor"):
                raise errors.Unavailable(
                    f"no supervisor of robot {self.robot_id} on the bus", errors.SUPERVISOR_UNAVAILABLE
                )
            s = self.view.fresh_state()
            if s is not None and (s.latched or s.mode == Mode.BRAKE):
                raise errors.Conflict(
                    f"the supervisor is {'latched' if s.latched else 'braking'} ({s.reason}): "
                    "acknowledge or cancel first",
                    errors.SUPERVISOR_LATCHED,
                )
            if s is not None and s.active_goal is not None and s.active_goal.active:
                known = self._missions.get(s.mission_id) or self.db.get_mission(s.mission_id)
                whose = (
                    f"which this service recorded as {known.state.value} ({known.reason})"
                    if known is not None and known.robot_id == self.robot_id
                    else "which this service did not create"
                )
                raise errors.Conflict(
                    f"the robot is executing mission {s.mission_id!r}, {whose}", errors.ROBOT_BUSY
                )
            mission_id = "m-" + uuid.uuid4().hex[:12]
            robot_s = self.view.robot_time_s()
            m = MissionRecord(
                id=mission_id,
                robot_id=self.robot_id,
                name=req.name,
                goals=[GoalRecord(i, g.x, g.y, g.on_failure, g.goal_tol_m) for i, g in enumerate(req.goals)],
                safe_site=GoalRecord(
                    SAFE_SITE_INDEX, req.safe_site.x, req.safe_site.y, heading_rad=req.safe_site.heading_rad
                ),
                goal_tol_m=req.goal_tol_m,
                on_failure=req.on_failure,
                planner=req.planner,
                created_at=utc_now(),
                created_s=robot_s,
                published_wall=self.clock(),
            )
            faults = [self._fault_for(f, m, ("body", "faults", i), robot_s) for i, f in enumerate(req.faults)]
            m.fault_ids = [row.id for row, _ in faults]
            with self.db.transaction() as conn:
                self.db.save_mission(m, conn)
                for row, _ in faults:
                    self.db.add_fault(conn, row)
            # Committed first, published second: the supervisor never drives a mission this service could
            # forget in a crash. If the bus refuses, the mission stays pending and tick() re-sends it.
            self._missions[m.id] = m
            try:
                self._pub_goal.put(m.to_mission_goal(robot_s or 0.0))
                for _, msg in faults:
                    self._pub_fault.put(msg)
            except Exception:
                log.exception("mission %s is stored but could not be published: it will be re-sent", m.id)
            self._bump()
            log.info("mission %s: %d goals sent to the supervisor", m.id, len(m.goals))
            return m

    def cancel_mission(self, mission_id: str) -> tuple[MissionRecord, int]:
        """Ask the supervisor to cancel; returns the mission and a mark for :meth:`wait_transition`."""
        with self._changed:
            m = self.mission(mission_id)
            if m.terminal:
                raise errors.Conflict(
                    f"mission {m.id} has ended ({m.state.value})", errors.MISSION_NOT_ACTIVE
                )
            mark = self._mark()
            self._pub_control.put(
                MissionControl(stamp_s=self.view.robot_time_s() or 0.0, mission_id=m.id, op="cancel")
            )
            if m.state == MissionState.PENDING:
                m.state, m.reason, m.detail = (
                    MissionState.CANCELLED,
                    "cancelled",
                    "cancelled before it started",
                )
                m.ended_s = self.view.robot_time_s()
                self._save(m)
            return m, mark

    def hold(self, code: HoldCode, detail: str) -> int:
        """Ask the supervisor to hold the robot, in any mode, with or without a mission; returns a mark.

        Sent whatever this service believes of the supervisor (a stale view must never keep a stop from
        going out); raises :class:`~services.mission.errors.Unavailable` only if the bus refuses it.
        """
        with self._changed:
            live = self._live()
            mark = self._mark()
            msg = MissionControl(
                stamp_s=self.view.robot_time_s() or 0.0,
                mission_id=live.id if live is not None else "",
                op="hold",
                code=code,
                detail=detail,
            )
            try:
                self._pub_control.put(msg)
            except Exception as exc:
                log.exception("the hold of robot %s could not be published", self.robot_id)
                raise errors.Unavailable(
                    f"the hold of robot {self.robot_id} could not be published: {exc}",
                    errors.SUPERVISOR_UNAVAILABLE,
                ) from exc
            log.warning("operator hold (%s) of robot %s sent: %s", code, self.robot_id, detail)
            return mark

    def acknowledge(self, mission_id: str | None) -> tuple[MissionRecord | None, str, int]:
        """Ask the supervisor to resume a latched, stopped mission at the goal after the aborted one.

        Returns the mission (None: a hold of a robot without a mission of ours), the mission id the
        acknowledge named, and a mark for :meth:`wait_transition`.
        """
        with self._changed:
            m = self.mission(mission_id) if mission_id else self._live()
            s = self.view.fresh_state()
            if m is None and s is not None and s.latched:
                # A latched robot with no mission in progress here: a hold, a fault after the mission had
                # completed (a completed mission stays watched), a fault after a cancel, or an experiment
                # script's mission. The acknowledge names the supervisor's own mission and the supervisor
                # decides; refusing it here left the robot latched with no way out through the API.
                mark = self._mark()
                self._pub_control.put(
                    MissionControl(
                        stamp_s=self.view.robot_time_s() or 0.0, mission_id=s.mission_id, op="acknowledge"
                    )
                )
                return None, s.mission_id, mark
            if m is None:
                raise errors.Conflict("no mission is in progress", errors.NO_ACTIVE_MISSION)
            if m.state != MissionState.AWAITING_ACK:
                raise errors.Conflict(
                    f"mission {m.id} is {m.state.value}: only a latched, stopped robot can be acknowledged",
                    errors.NOTHING_TO_ACKNOWLEDGE,
                )
            mark = self._mark()
            self._pub_control.put(
                MissionControl(stamp_s=self.view.robot_time_s() or 0.0, mission_id=m.id, op="acknowledge")
            )
            return m, m.id, mark

    def wait_transition(
        self, mark: int, mission_id: str | None, reasons: frozenset[str], timeout_s: float
    ) -> Transition | None:
        """The first transition after ``mark`` with one of ``reasons``, for the mission or id-less.

        ``mission_id`` None: for any mission.
        """
        deadline = self.clock() + timeout_s
        with self._changed:
            while True:
                for row_id, t in self._recent:
                    ours = mission_id is None or t.mission_id in (mission_id, "")
                    if row_id > mark and t.reason in reasons and ours:
                        return t
                left = deadline - self.clock()
                if left <= 0:
                    return None
                self._changed.wait(min(left, 0.1))

    def wait_state(self, accept: Callable[[SupervisorState], bool], timeout_s: float) -> bool:
        """Wait (wall time) until the latest supervisor state satisfies ``accept``; whether it did."""
        deadline = self.clock() + timeout_s
        with self._changed:
            while True:
                latest = self.view.latest(Topic.SUPERVISOR)
                if latest is not None and isinstance(latest.msg, SupervisorState) and accept(latest.msg):
                    return True
                left = deadline - self.clock()
                if left <= 0:
                    return False
                self._changed.wait(min(left, 0.05))

    def inject_fault(self, req: FaultCreate) -> FaultRow:
        """Store and publish one fault, or raise and do neither."""
        with self._changed:
            targets = self._fault_targets(req.kind)
            if not any(self.alive.is_alive(self.robot_id, t) for t in targets):
                raise errors.Unavailable(
                    f"{' or '.join(targets)} of robot {self.robot_id} is not on the bus",
                    errors.FAULT_TARGET_UNAVAILABLE,
                )
            mission = self.mission(req.mission_id) if req.mission_id else self._live()
            row, msg = self._fault_for(req, mission, ("body",), self.view.robot_time_s())
            with self.db.transaction() as conn:
                self.db.add_fault(conn, row)
            # Committed before it is published, as a mission is: a fault that acts is always on record.
            self._pub_fault.put(msg)
            self._bump()
            log.info("fault %s (%s) injected: %s", row.id, row.kind, row.bus_trigger)
            return row

    def _fault_for(
        self,
        req: FaultCreate,
        mission: MissionRecord | None,
        loc: tuple[str | int, ...],
        robot_s: float | None,
    ) -> tuple[FaultRow, Fault]:
        trig = req.trigger
        if isinstance(trig, TriggerAtGoal):
            if mission is None:
                raise errors.Conflict(
                    "an at_goal trigger needs a mission in progress", errors.NO_ACTIVE_MISSION
                )
            where = (*loc, "trigger", "at_goal_index")
            if trig.at_goal_index >= len(mission.goals):
                raise errors.Invalid(
                    f"at_goal_index {trig.at_goal_index} is out of range: mission {mission.id} has "
                    f"{len(mission.goals)} goals, indexed from 0",
                    where,
                )
            goal = mission.goals[trig.at_goal_index]
            if goal.state in (GoalState.REACHED, GoalState.ABORTED) or mission.terminal:
                raise errors.Invalid(
                    f"goal {trig.at_goal_index} of mission {mission.id} has already ended "
                    f"({goal.state.value}, mission {mission.state.value})",
                    where,
                )
            bus_trigger = FaultTrigger(type="at_goal", goal_index=trig.at_goal_index)
        elif isinstance(trig, TriggerAfter):
            if robot_s is None:
                raise errors.Conflict("no robot time seen on the bus yet", errors.ROBOT_TIME_UNKNOWN)
            bus_trigger = FaultTrigger(type="at_time", at_s=robot_s + trig.after_s)
        elif isinstance(trig, TriggerAtTime):
            bus_trigger = FaultTrigger(type="at_time", at_s=trig.at_s)
        else:
            bus_trigger = FaultTrigger(type="now")
        fault_id = "f-" + uuid.uuid4().hex[:12]
        msg = Fault(
            stamp_s=robot_s or 0.0,
            fault_id=fault_id,
            kind=req.kind,
            wheel=req.wheel,
            magnitude=req.magnitude,
            duration_s=req.duration_s,
            trigger=bus_trigger,
        )
        row = FaultRow(
            id=fault_id,
            robot_id=self.robot_id,
            mission_id=mission.id if mission is not None else None,
            kind=req.kind.value,
            wheel=req.wheel,
            magnitude=req.magnitude,
            duration_s=req.duration_s,
            trigger=trig.model_dump(),
            bus_trigger=bus_trigger.model_dump(exclude_none=True),
            created_at=utc_now(),
            created_s=robot_s,
            transition_mark=self.db.last_transition_id(),
        )
        return row, msg

    @staticmethod
    def _fault_targets(kind: FaultKind) -> tuple[str, ...]:
        if kind in POSE_FAULTS:
            return ("localization",)
        if kind in WHEEL_FAULTS:
            return ("robot",)
        if kind in CAMERA_FAULTS:
            return ("camera",)
        return ("localization", "robot", "camera")

    # -- mission history ---------------------------------------------------------------------------

    def _sampled_mission(self) -> MissionRecord | None:
        """The mission the history is taken for: the live one; or, none being live, a completed one whose
        brake is still going on. A fault on arrival at the last goal completes the mission and then brakes
        and returns to the safe site (the paper's tables 7 and 8): that return is part of the mission's
        story, up to the robot at rest awaiting an acknowledge (one sample of that, then no more)."""
        live = self._live()
        if live is not None:
            return None if live.state == MissionState.PENDING else live
        s = self.view.fresh_state()
        if s is None or not s.mission_id or s.mode not in (Mode.BRAKE, Mode.SAFE_RETURN):
            return None
        m = self._missions.get(s.mission_id)
        if m is None or m.state != MissionState.COMPLETED or m.id == self._brake_sampled:
            return None
        return m

    def _sample(self, stamp_s: float, now: float) -> None:
        """Take a history sample if ``stamp_s`` opens a new :data:`HISTORY_PERIOD_S` slot of robot time."""
        live = self._sampled_mission()
        if live is None:
            return
        bucket = math.floor(stamp_s / HISTORY_PERIOD_S + 1e-6)
        last = self._sample_bucket
        restart = round(HISTORY_RESTART_S / HISTORY_PERIOD_S)
        if last is not None and last - restart <= bucket <= last:
            return
        self._sample_bucket = bucket
        self._samples.append(self._sample_row(live.id, stamp_s))
        if live.terminal:
            s = self.view.fresh_state()
            if s is not None and s.reason in AWAITING_REASONS:
                self._brake_sampled = live.id  # at rest after the brake: the story ends here
        if self._samples_wall is None:
            self._samples_wall = now
        if len(self._samples) >= HISTORY_BATCH:
            self._flush_samples()

    def _known(self, topic: Topic, t_s: float) -> object | None:
        return self.view.known(topic, t_s, HISTORY_STALE_S)

    def _sample_row(self, mission_id: str, t_s: float) -> SampleRow:
        """The latest value of every stream, as known at robot time ``t_s``."""
        # The fields are gathered first and the row built once: a dataclasses.replace per stream cost
        # more than the rest of the sample (10 per robot second).
        known: dict[str, Any] = {}
        pose = self._known(Topic.POSE, t_s)
        if isinstance(pose, Pose) and pose.valid:
            known.update(x=pose.x_m, y=pose.y_m, theta=pose.theta_rad)
        ref = self._known(Topic.REFERENCE, t_s)
        if isinstance(ref, Reference):
            known.update(v_ref=ref.v_mps, omega_ref=ref.omega_radps)
        cmd = self._known(Topic.COMMAND, t_s)
        if isinstance(cmd, Command):
            known.update(v_cmd=cmd.v_mps, omega_cmd=cmd.omega_radps)
        tel = self._known(Topic.TELEMETRY, t_s)
        if isinstance(tel, Telemetry):
            w, u = tel.wheel_speed_mps, tel.u  # four each (the model says so)
            known.update(
                v_meas=tel.v_meas_mps,
                omega_meas=tel.omega_meas_radps,
                wheel_speed_mps=(w[0], w[1], w[2], w[3]),
                u=(u[0], u[1], u[2], u[3]),
            )
        sup = self._known(Topic.SUPERVISOR, t_s)
        if isinstance(sup, SupervisorState):
            known.update(mode=sup.mode.value, rho=sup.rho, E=sup.E_m, O=sup.O_m)
            if sup.mission_id:
                known.update(circle_x=sup.circle_x_m, circle_y=sup.circle_y_m)
        return SampleRow(mission_id, t_s, **known)

    def _flush_samples(self) -> None:
        """Commit the waiting samples (caller holds the lock); a failed commit is logged, never raised."""
        rows, self._samples, self._samples_wall = self._samples, [], None
        if not rows:
            return
        try:
            self.db.add_samples(rows)
        except sqlite3.Error:
            self.history_dropped += len(rows)
            log.exception("%d history samples of robot %s could not be stored", len(rows), self.robot_id)

    def history(self, mission_id: str, max_samples: int) -> tuple[MissionRecord, list[SampleRow], int]:
        """One of this robot's missions, its samples (at most ``max_samples``, evenly spread) and how many
        are stored."""
        with self._lock:
            m = self.mission(mission_id)
            self._flush_samples()
        return m, self.db.list_samples(m.id, max_samples), self.db.count_samples(m.id)

    def history_pages(self, mission_id: str) -> tuple[MissionRecord, Iterator[list[SampleRow]]]:
        """One of this robot's missions and its whole history, read a page at a time as it is consumed."""
        with self._lock:
            m = self.mission(mission_id)
            self._flush_samples()
        return m, self.db.sample_pages(m.id)

    # -- reads -------------------------------------------------------------------------------------

    def mission(self, mission_id: str) -> MissionRecord:
        """One of this robot's missions (another robot's is not found here: each robot has its own)."""
        with self._lock:
            m = self._missions.get(mission_id) or self.db.get_mission(mission_id)
        if m is None or m.robot_id != self.robot_id:
            raise errors.NotFound(f"no mission {mission_id!r}", errors.MISSION_NOT_FOUND)
        return m

    def missions(
        self, states: Sequence[str] = (), limit: int = 50, offset: int = 0
    ) -> tuple[list[MissionRecord], int]:
        """This robot's missions, newest first, and how many match in all."""
        return self.db.list_missions(self.robot_id, states, limit, offset)

    def count_missions(self, state: str) -> int:
        return self.db.list_missions(self.robot_id, [state], limit=0)[1]

    def transitions(
        self, mission_id: str | None = None, after_id: int = 0, limit: int = 100, newest_first: bool = True
    ) -> list[TransitionRow]:
        """This robot's transition log (of one mission if named)."""
        return self.db.list_transitions(self.robot_id, mission_id, after_id, limit, newest_first)

    def count_transitions(self, mission_id: str | None = None) -> int:
        return self.db.count_transitions(self.robot_id, mission_id)

    def faults(
        self, mission_id: str | None = None, limit: int = 50, offset: int = 0
    ) -> tuple[list[FaultRow], int]:
        """This robot's injected faults, newest first, and how many match in all."""
        return self.db.list_faults(self.robot_id, mission_id, limit, offset)

    def fault(self, fault_id: str) -> FaultRow | None:
        """One of this robot's faults (another robot's is not found here)."""
        row = self.db.get_fault(fault_id)
        return row if row is not None and row.robot_id == self.robot_id else None

    def reaction_to(self, fault: FaultRow, applied_s: float, window_s: float) -> list[TransitionRow]:
        """The supervisor's transitions within ``window_s`` robot s after ``fault`` was applied."""
        return self.db.reaction_to(fault, applied_s, window_s)

    def database_ok(self) -> bool:
        """Whether the database answers."""
        try:
            self.db.schema_version()
        except sqlite3.Error:
            return False
        return True

    def live_mission(self) -> MissionRecord | None:
        with self._lock:
            return self._live()

    def recent_transitions(self, n: int = 10) -> list[tuple[int, Transition]]:
        with self._lock:
            return list(self._recent)[-n:]

    # -- internals ---------------------------------------------------------------------------------

    def _live(self) -> MissionRecord | None:
        live = [m for m in self._missions.values() if not m.terminal]
        return max(live, key=lambda m: m.created_at) if live else None

    def _candidates(self, mission_id: str) -> list[MissionRecord]:
        if mission_id:
            m = self._missions.get(mission_id)
            return [m] if m is not None else []
        live = self._live()
        return [live] if live is not None else []

    def _withdraw(self, m: MissionRecord) -> None:
        """Cancel a mission this service has given up on (failed), in case the supervisor runs it after all
        (a late goal, a state that crossed another): the robot must not drive a mission nobody follows. A
        supervisor without it refuses the cancel, which changes nothing there."""
        log.warning("mission %s failed (%s): cancelling it on the supervisor", m.id, m.reason)
        try:
            self._pub_control.put(
                MissionControl(stamp_s=self.view.robot_time_s() or 0.0, mission_id=m.id, op="cancel")
            )
        except Exception:
            log.exception("the cancel of failed mission %s could not be published", m.id)

    def _mark(self) -> int:
        return self._recent[-1][0] if self._recent else self.db.last_transition_id()

    def _save(self, m: MissionRecord) -> None:
        self.db.save_mission(m)
        self._bump()

    def _bump(self) -> None:
        self.events_version += 1
        self._changed.notify_all()
        # Finished missions stay in memory briefly (late goal events); old ones are read from the DB.
        if len(self._missions) > 50:
            for mid in [k for k, v in self._missions.items() if v.terminal][:-10]:
                del self._missions[mid]
