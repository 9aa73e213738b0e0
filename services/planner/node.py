"""The planner service: the frozen greedy Q-policy on the bus (paper section 2, online operation).

Contract
--------
| key | direction | model | rate |
|---|---|---|---|
| goalreach/<id>/pose | in | Pose | 20 Hz (one reference answers each pose) |
| goalreach/<id>/active_goal | in | ActiveGoal | on change (from the supervisor) |
| goalreach/<id>/supervisor | in | SupervisorState | every T_s (its ``active_goal`` is used too) |
| goalreach/<id>/reference | out | Reference | exactly one per pose, ``stamp_s`` = the pose's stamp |
| goalreach/<id>/goal_event | out | GoalEvent | once per goal, when reached and the reference is at rest |
| goalreach/<id>/alive/planner | token | | while running |

Behaviour (the pure part is :class:`~services.planner.policy.PlannerCore`):

* with a valid pose and an active goal, the reference is the policy's (v, omega), integrated by equation 5
  from the chosen accelerations; d and e come from the measured pose;
* once d <= goalTol the reference brakes to rest; at rest the planner publishes the goal event (final = the
  pose, error = its distance to the goal) *before* the reference of the same stamp, which then says
  ``goal_reached``; a goal with ``heading_rad`` (the safe site's parking heading) first turns in place to
  within its ``heading_tol_rad`` and counts as at rest after that turn;
* an invalid pose or no active goal gives ``valid = false`` and v = omega = 0, while the planner's own
  (v, omega) brake toward zero within the acceleration limits, so the reference resumes from a speed the
  robot can have; the same braking runs while the supervisor is in BRAKE;
* a new (mission_id, goal_index, goal) resets the per-goal state.

Clock: in lockstep the planner answers the pose of stamp t only once it holds a supervisor state with stamp
>= t - 0.05 s (waiting at most ``lockstep_timeout_s`` wall seconds, and only while the supervisor's token is
present), so every run acts on the same supervisor decision; in real time it uses the latest one.

Threads: messages are handled in the Zenoh callbacks, under one lock, and a pose that can be answered is
answered (and the reference published) right there; a pose that must wait for the supervisor is queued and
answered by the callback of the state it waits for. The worker thread (``run``) only enforces the wait's
timeout. (A hand-off to a worker thread cost a thread wake-up per pose on the lockstep critical path.)
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass

from pydantic import ValidationError

from services.planner.policy import Goal, PlannerCore, PlannerOutput
from shared.bus import AliveSet, Bus, CallbackGate, Received
from shared.keys import Topic
from shared.messages import ActiveGoal, GoalEvent, GoalStatus, Mode, Point, Pose, Reference, SupervisorState
from shared.params import load_params
from shared.settings import Settings

log = logging.getLogger(__name__)

STAMP_EPS_S = 1e-6
# Robot seconds a goal's stamp may go back before it counts as a new robot session (robot time started over)
# rather than a late message.
ROBOT_TIME_BACK_S = 2.0
MAX_PENDING = 200  # queued poses (10 s of frames)


@dataclass
class PlannerNodeStats:
    poses: int = 0
    references: int = 0
    goal_events: int = 0
    lockstep_waits: int = 0
    lockstep_timeouts: int = 0


class PlannerNode:
    """Wires a :class:`PlannerCore` to the bus: inputs are handled in the Zenoh callbacks under the lock of
    its :class:`~shared.bus.CallbackGate`; ``run`` only times out the poses that wait for the supervisor."""

    def __init__(self, bus: Bus, settings: Settings, core: PlannerCore) -> None:
        self.bus = bus
        self.settings = settings
        self.core = core
        self.lockstep = settings.clock.mode == "lockstep"
        # The supervisor state may be one T_s older than the pose it gates (table 11's T_s, not a copy).
        self.supervisor_lag_s = load_params(settings.profile).supervisor.T_s
        self.alive = AliveSet()
        self.stats = PlannerNodeStats()
        self.supervisor: SupervisorState | None = None
        self.goal_stamp_s = -math.inf  # robot time of the goal last applied, from either topic
        self._gate = CallbackGate(on_error=self._on_error)
        self._lock = self._gate.lock
        # Bounded: poses wait here only in lockstep, one lockstep timeout at most each; a flood drops the
        # oldest (the supervisor then sees that frame's reference missing, which it handles).
        self._pending: deque[Pose] = deque(maxlen=MAX_PENDING)
        self.errors = 0
        self._answering: Pose | None = None
        self._head_deadline: float | None = None  # when the oldest queued pose stops waiting
        self._pub_reference = bus.publisher(Topic.REFERENCE)
        self._pub_event = bus.publisher(Topic.GOAL_EVENT)
        for topic in (Topic.POSE, Topic.ACTIVE_GOAL, Topic.SUPERVISOR):
            bus.subscribe(topic, self._gate.wrap(self._receive))
        bus.watch_alive(self._on_alive)
        bus.declare_alive()

    def _on_alive(self, robot_id: str, service: str, alive: bool) -> None:
        self.alive.update(robot_id, service, alive)
        with self._lock:
            if not self._gate.closed:
                self._serve()  # queued poses stop waiting for a supervisor that went away

    def _receive(self, item: Received) -> None:
        self._take(item)
        self._serve()

    def _on_error(self, item: Received, exc: Exception) -> None:
        """The core raised: answer the pose (if it was one) with an invalid, zero reference, so the
        supervisor sees a planner that cannot plan rather than one that went silent."""
        self.errors += 1
        pose, self._answering = self._answering, None
        if pose is not None:
            self._pub_reference.put(Reference(stamp_s=pose.stamp_s, v_mps=0.0, omega_radps=0.0, valid=False))

    # -- inputs ------------------------------------------------------------------------------------

    def _set_active_goal(self, msg: ActiveGoal) -> None:
        goal = (
            Goal(
                msg.mission_id,
                msg.goal_index,
                msg.x_m,
                msg.y_m,
                msg.goal_tol_m,
                msg.is_safe_site,
                msg.attempt,
                msg.planner,
                msg.heading_rad,
                msg.heading_tol_rad,
            )
            if msg.active
            else None
        )
        if self.core.set_goal(goal):
            log.info(
                "goal %s",
                f"{msg.mission_id}[{msg.goal_index}] at ({msg.x_m:.2f}, {msg.y_m:.2f})" if goal else "none",
            )

    def _take(self, item: Received | None) -> None:
        """Apply a non-pose input now; queue a pose for answering."""
        if item is None:
            return
        msg = item.msg
        if isinstance(msg, Pose):
            self._pending.append(msg)
        elif isinstance(msg, ActiveGoal):
            if msg.stamp_s >= self.goal_stamp_s or self._time_went_back(msg.stamp_s):
                self.goal_stamp_s = msg.stamp_s
                self._set_active_goal(msg)
        elif isinstance(msg, SupervisorState):
            if (
                self.supervisor is None
                or msg.stamp_s >= self.supervisor.stamp_s
                or self._time_went_back(msg.stamp_s, self.supervisor.stamp_s)
            ):
                # Only the newest state may set the goal: a late, older state must not revive an old goal.
                self.supervisor = msg
                # The goal topic and the state topic can cross on the way: the state published just before
                # a goal change, at the same stamp, may land after it. A state's goal therefore counts only
                # when it is strictly newer than the goal last applied (each change also comes on the goal
                # topic, so nothing is missed; the states are for a planner that joins late).
                if msg.active_goal is not None and (
                    msg.stamp_s > self.goal_stamp_s or self._time_went_back(msg.stamp_s)
                ):
                    self.goal_stamp_s = msg.stamp_s
                    self._set_active_goal(msg.active_goal)

    def _time_went_back(self, stamp_s: float, last_s: float | None = None) -> bool:
        last = self.goal_stamp_s if last_s is None else last_s
        return stamp_s < last - ROBOT_TIME_BACK_S

    def _supervisor_ready(self, stamp_s: float) -> bool:
        sup = self.supervisor
        return sup is not None and sup.stamp_s >= stamp_s - self.supervisor_lag_s - STAMP_EPS_S

    def _serve(self) -> None:
        """Answer queued poses in order while they may be answered (the caller holds the lock)."""
        while self._pending:
            pose = self._pending[0]
            if self.lockstep and not self._may_answer(pose.stamp_s):
                if self._head_deadline is None:
                    self.stats.lockstep_waits += 1
                    self._head_deadline = time.monotonic() + self.settings.clock.lockstep_timeout_s
                    self._lock.notify()
                return
            self._pending.popleft()
            self._head_deadline = None
            self._answer(pose)

    def _may_answer(self, stamp_s: float) -> bool:
        """Lockstep: the supervisor state for this stamp is in, or no supervisor is there to send it."""
        return self._supervisor_ready(stamp_s) or not self.alive.is_alive(self.bus.robot_id, "supervisor")

    # -- outputs -----------------------------------------------------------------------------------

    def _answer(self, pose: Pose) -> None:
        self._answering = pose  # answered by _on_error if the core raises
        self.stats.poses += 1
        hold = self.supervisor is not None and self.supervisor.mode == Mode.BRAKE
        valid = pose.valid and all(math.isfinite(v) for v in (pose.x_m, pose.y_m, pose.theta_rad))
        out: PlannerOutput = self.core.step(pose.x_m, pose.y_m, pose.theta_rad, valid=valid, hold=hold)
        goal = self.core.goal
        mission_id = goal.mission_id if goal else ""
        goal_index = goal.goal_index if goal else -1
        try:
            if out.rest_event and goal is not None:
                self._pub_event.put(
                    GoalEvent(
                        stamp_s=pose.stamp_s,
                        mission_id=mission_id,
                        goal_index=goal_index,
                        is_safe_site=goal.is_safe_site,
                        goal=Point(x=goal.x_m, y=goal.y_m),
                        final=Point(x=pose.x_m, y=pose.y_m),
                        error_m=out.final_error_m,
                        status=GoalStatus.REACHED,
                    )
                )
                self.stats.goal_events += 1
                log.info(
                    "goal %s[%d] reached, at rest %.3f m from it", mission_id, goal_index, out.final_error_m
                )
            reference = Reference(
                stamp_s=pose.stamp_s,
                v_mps=out.v_mps if out.valid else 0.0,
                omega_radps=out.omega_radps if out.valid else 0.0,
                valid=out.valid,
                goal_index=goal_index,
                mission_id=mission_id,
                attempt=goal.attempt if goal else 0,
                goal_reached=out.goal_reached,
                d_m=out.d_m,
                e_rad=out.e_rad,
                state_index=out.state_index,
                action_raw=out.action_raw,
                action_exec=out.action_exec,
                hysteresis_active=out.hysteresis_active,
                zero_lock_active=out.zero_lock_active,
            )
        except ValidationError as exc:
            # Out-of-contract numbers (a pose far outside the bounds of Point): answer invalid, never crash.
            log.warning(
                "pose at t = %.2f s gave an out-of-contract output (%s); answering invalid", pose.stamp_s, exc
            )
            reference = Reference(stamp_s=pose.stamp_s, v_mps=0.0, omega_radps=0.0, valid=False)
        self._pub_reference.put(reference)
        self._answering = None
        self.stats.references += 1

    # -- main loop ---------------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> PlannerNodeStats:
        """Enforce the lockstep wait's timeout until ``stop`` is set."""
        with self._lock:
            try:
                while not stop.is_set():
                    deadline = self._head_deadline
                    if deadline is not None and self._pending and time.monotonic() >= deadline:
                        pose = self._pending.popleft()
                        self._head_deadline = None
                        self.stats.lockstep_timeouts += 1
                        log.warning(
                            "lockstep: no supervisor state for t = %.2f s after %.1f s; answering anyway",
                            pose.stamp_s,
                            self.settings.clock.lockstep_timeout_s,
                        )
                        self._answer(pose)
                        self._serve()
                        continue
                    left = 0.1 if deadline is None else max(0.0, min(0.1, deadline - time.monotonic()))
                    self._lock.wait(left)
            finally:
                self._gate.closed = True  # under the lock
        return self.stats
