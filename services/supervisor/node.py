"""The supervisor service on the bus: evaluates once per camera frame and gates the planner's reference.

Contract
--------
| key | direction | model | when |
|---|---|---|---|
| goalreach/<id>/pose | in | Pose | 20 Hz |
| goalreach/<id>/reference | in | Reference | 20 Hz, one per pose (same stamp) |
| goalreach/<id>/clock | in | Clock | the robot's time, 20 Hz: staleness and lost processes |
| goalreach/<id>/mission_goal | in | MissionGoal | a goal sequence |
| goalreach/<id>/mission_control | in | MissionControl | cancel / acknowledge |
| goalreach/<id>/command | out | Command | one per evaluation (stamp = the frame) |
| goalreach/<id>/supervisor | out | SupervisorState | one per evaluation, and every 0.5 s wall when idle |
| goalreach/<id>/active_goal | out | ActiveGoal | on change (and with every idle re-publication) |
| goalreach/<id>/transition | out | Transition | one per mode change or operator event |
| goalreach/<id>/goal_event | out | GoalEvent | for aborted goals (the planner reports reached ones) |
| goalreach/<id>/alive/supervisor | token | | while running |

Evaluation is triggered when the pose and the reference of the same frame have both arrived, so a lockstep
run evaluates the same data every time. If the frame's data never comes, the robot's clock (``clock``)
triggers an evaluation without it once the streams are stale (> T_lost) or a required process has gone.

Threads: messages are handled in the Zenoh callbacks under one lock, so the command of a frame is published
from the callback of the message that completes it (no thread hand-off on the lockstep critical path); the
worker thread (``run``) only re-publishes the state while nothing happens.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from services.supervisor.core import (
    REQUIRED_SERVICES,
    Decision,
    GoalTarget,
    MissionRejected,
    PoseSample,
    RefSample,
    Supervisor,
)
from shared.bus import AliveSet, Bus, CallbackGate, Received
from shared.keys import Topic
from shared.messages import (
    ActiveGoal,
    Clock,
    Command,
    GoalEvent,
    GoalStatus,
    MissionControl,
    MissionGoal,
    Point,
    Pose,
    Reference,
    SupervisorState,
    Transition,
)
from shared.settings import Settings

log = logging.getLogger(__name__)
REPUBLISH_S = 0.5


def _key(stamp_s: float) -> int:
    return round(stamp_s * 1e6)


class SupervisorNode:
    def __init__(self, bus: Bus, settings: Settings, core: Supervisor) -> None:
        self.bus = bus
        self.core = core
        self.frame_s = core.params.T_s
        self._gate = CallbackGate()
        self._lock = self._gate.lock
        self.alive = AliveSet()
        self.poses: dict[int, PoseSample] = {}
        self.refs: dict[int, RefSample] = {}
        self.last_eval_s = -1.0
        self.robot_s = 0.0
        self._last_publish = 0.0
        self._pub_cmd = bus.publisher(Topic.COMMAND)
        self._pub_state = bus.publisher(Topic.SUPERVISOR)
        self._pub_transition = bus.publisher(Topic.TRANSITION)
        self._pub_goal = bus.publisher(Topic.ACTIVE_GOAL)
        self._pub_event = bus.publisher(Topic.GOAL_EVENT)
        for topic in (Topic.POSE, Topic.REFERENCE, Topic.CLOCK, Topic.MISSION_GOAL, Topic.MISSION_CONTROL):
            bus.subscribe(topic, self._gate.wrap(self.handle))
        bus.watch_alive(self._on_alive)
        bus.declare_alive()

    def _on_alive(self, robot_id: str, service: str, alive: bool) -> None:
        self.alive.update(robot_id, service, alive)

    def missing(self) -> frozenset[str]:
        return frozenset(REQUIRED_SERVICES) - self.alive.services(self.bus.robot_id)

    # -- inputs ------------------------------------------------------------------------------------

    def handle(self, item: Received) -> None:
        msg = item.msg
        if isinstance(msg, Pose):
            self.robot_s = max(self.robot_s, msg.stamp_s)
            self.poses[_key(msg.stamp_s)] = PoseSample(msg.x_m, msg.y_m, msg.theta_rad, msg.valid)
            self._try_pair(msg.stamp_s)
        elif isinstance(msg, Reference):
            self.refs[_key(msg.stamp_s)] = RefSample(
                msg.v_mps, msg.omega_radps, msg.valid, msg.goal_reached, msg.mission_id, msg.goal_index
            )
            self._try_pair(msg.stamp_s)
        elif isinstance(msg, Clock):
            self.robot_s = max(self.robot_s, msg.stamp_s)
            self._clock(msg.stamp_s)
        elif isinstance(msg, MissionGoal):
            self._operator(lambda: self.core.load_mission(msg, self.robot_s), msg.mission_id, "mission_goal")
        elif isinstance(msg, MissionControl):
            self._operator(
                lambda: self.core.control(msg.op, msg.mission_id, self.robot_s), msg.mission_id, msg.op
            )

    def _operator(self, action: Callable[[], None], mission_id: str, what: str) -> None:
        try:
            action()
        except MissionRejected as exc:
            log.warning("%s for mission %s rejected: %s", what, mission_id, exc)
            mode = self.core.mode
            self._pub_transition.put(
                Transition(
                    stamp_s=self.robot_s,
                    from_mode=mode,
                    to_mode=mode,
                    reason=f"{what}_rejected",
                    detail=str(exc)[:256],
                    mission_id=mission_id[:64],
                )
            )
            return
        self._publish(self.core.flush(), self.robot_s, command=False)

    def _try_pair(self, stamp_s: float) -> None:
        k = _key(stamp_s)
        if k in self.poses and k in self.refs:
            pose, ref = self.poses.pop(k), self.refs.pop(k)
            if stamp_s > self.last_eval_s:
                self._evaluate(stamp_s, pose, ref)
        # Forget frames that can no longer pair.
        for table in (self.poses, self.refs):
            for old in [s for s in table if s < k - _key(2.0)]:
                del table[old]

    def _clock(self, stamp_s: float) -> None:
        on_frame = abs(stamp_s / self.frame_s - round(stamp_s / self.frame_s)) < 1e-6
        if not on_frame or stamp_s <= self.last_eval_s:
            return
        missing = self.missing()
        stale = (
            self.last_eval_s >= 0 and stamp_s - self.last_eval_s > self.core.params.T_lost_s + self.frame_s
        )
        if (missing and self.core.target.active) or stale:
            self._evaluate(stamp_s, None, None, missing)

    # -- outputs -----------------------------------------------------------------------------------

    def _evaluate(
        self,
        stamp_s: float,
        pose: PoseSample | None,
        ref: RefSample | None,
        missing: frozenset[str] | None = None,
    ) -> None:
        self.last_eval_s = stamp_s
        decision = self.core.step(stamp_s, pose, ref, self.missing() if missing is None else missing)
        self._publish(decision, stamp_s, command=True)

    def _publish(self, d: Decision, stamp_s: float, command: bool) -> None:
        core = self.core
        for t in d.transitions:
            log.info("%s -> %s: %s %s", t.from_mode.value, t.to_mode.value, t.reason, t.detail)
            self._pub_transition.put(
                Transition(
                    stamp_s=t.stamp_s,
                    from_mode=t.from_mode,
                    to_mode=t.to_mode,
                    reason=t.reason,
                    detail=t.detail[:256],
                    mission_id=t.mission_id,
                    goal_index=t.goal_index,
                )
            )
        for g in d.goals:
            if g.status == "aborted":
                final = g.final or g.goal
                self._pub_event.put(
                    GoalEvent(
                        stamp_s=g.stamp_s,
                        mission_id=g.mission_id,
                        goal_index=g.goal_index,
                        goal=g.goal,
                        final=Point(x=final.x, y=final.y),
                        error_m=g.error_m or 0.0,
                        status=GoalStatus.ABORTED,
                    )
                )
        if d.target_changed:
            self._pub_goal.put(self._active_goal(stamp_s, core.target))
        if command:
            self._pub_cmd.put(
                Command(
                    stamp_s=stamp_s,
                    v_mps=d.v_mps,
                    omega_radps=d.omega_radps,
                    E_m=d.E_m,
                    O_m=d.O_m,
                    mode=d.mode,
                )
            )
        self._pub_state.put(self._state(stamp_s))
        self._last_publish = time.monotonic()

    def _active_goal(self, stamp_s: float, t: GoalTarget) -> ActiveGoal:
        return ActiveGoal(
            stamp_s=stamp_s,
            active=t.active,
            mission_id=t.mission_id,
            goal_index=t.goal_index,
            x_m=t.x_m,
            y_m=t.y_m,
            goal_tol_m=t.goal_tol_m,
            is_safe_site=t.is_safe_site,
        )

    def _state(self, stamp_s: float) -> SupervisorState:
        c = self.core
        return SupervisorState(
            stamp_s=stamp_s,
            mode=c.mode,
            reason=c.reason[:64],
            rho=c.E_m / c.O_m,
            E_m=c.E_m,
            O_m=c.O_m,
            latched=c.latched,
            mission_id=c.mission.mission_id if c.mission else "",
            goal_index=c.goal_index,
            goals_done=c.goals_done,
            active_goal=self._active_goal(stamp_s, c.target),
        )

    def run(self, stop: threading.Event) -> None:
        with self._lock:
            self._publish(self.core.flush(), 0.0, command=False)
        while not stop.wait(0.1):
            with self._lock:
                if time.monotonic() - self._last_publish > REPUBLISH_S:
                    # Late joiners (a restarted planner, the mission service) learn the state and goal.
                    stamp = max(self.last_eval_s, 0.0)
                    self._pub_goal.put(self._active_goal(stamp, self.core.target))
                    self._pub_state.put(self._state(stamp))
                    self._last_publish = time.monotonic()
        self._gate.close()
