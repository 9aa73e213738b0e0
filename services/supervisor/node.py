"""The supervisor service on the bus: evaluates once per camera frame and gates the planner's reference.

Contract
--------
| key | direction | model | when |
|---|---|---|---|
| goalreach/<id>/pose | in | Pose | 20 Hz |
| goalreach/<id>/reference | in | Reference | 20 Hz, one per pose (same stamp) |
| goalreach/<id>/clock | in | Clock | the robot's time, 20 Hz: staleness and lost processes |
| goalreach/<id>/mission_goal | in | MissionGoal | a goal sequence |
| goalreach/<id>/mission_control | in | MissionControl | cancel / acknowledge / hold (any mission) |
| goalreach/<id>/command | out | Command | one per evaluation (stamp = the frame) |
| goalreach/<id>/supervisor | out | SupervisorState | one per evaluation, and every 0.5 s wall when idle |
| goalreach/<id>/active_goal | out | ActiveGoal | on change (and with every idle re-publication) |
| goalreach/<id>/transition | out | Transition | one per mode change or operator event |
| goalreach/<id>/goal_event | out | GoalEvent | for aborted goals (the planner reports reached ones) |
| goalreach/<id>/alive/supervisor | token | | while running |

Evaluation is triggered when the pose and the reference of the same frame have both arrived, so a lockstep
run evaluates the same data every time. If the frame's data never comes, the robot's clock (``clock``)
triggers an evaluation without it once the streams are stale (> T_lost) or a required process has gone.

Fail safe (README "Fail safe"): every stamp is checked against the robot clock (the ``clock`` topic, or
the poses while no clock has come) by :class:`shared.stamps.StampGuard`: a clock that goes backwards or
jumps implausibly far ahead is dropped and counted, a pose or reference more than ``AHEAD_PERIODS`` T_s ahead
of the clock too; a clock with a new epoch (a robot restart) clears the frame tables and the core brakes
and holds. An exception of the core is caught: the core is told (``internal_error``) and a Brake command
ramping down from the last one published goes out, so a failing evaluation never silently drops the
command. With ``state_dir`` set, the core's snapshot (mission, latch, progress) is written atomically
after every change, before anything is published, and synced to disk by a thread of its own
(:class:`SnapshotFile`: an fsync once stalled the control path for 560 ms); a restarted supervisor resumes
from it.

Threads: messages are handled in the Zenoh callbacks under one lock, so the command of a frame is published
from the callback of the message that completes it (no thread hand-off on the lockstep critical path); the
worker thread (``run``) only re-publishes the state while nothing happens.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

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
    Mode,
    Point,
    Pose,
    Reason,
    Reference,
    SupervisorState,
    Transition,
)
from shared.settings import Settings
from shared.stamps import StampVerdict, guard_for

log = logging.getLogger(__name__)
REPUBLISH_S = 0.5
# A pose or reference may be this many supervisor periods ahead of the robot clock (plus the clock's
# rate window, see _plausible): in lockstep a frame's pose can overtake that frame's clock tick.
AHEAD_PERIODS = 2


def state_file(state_dir: Path, robot_id: str) -> Path:
    """Where the supervisor of ``robot_id`` persists its snapshot."""
    return state_dir / robot_id / "supervisor.json"


def write_atomic(path: Path, data: bytes, durable: bool = True) -> None:
    """Replace ``path`` by ``data`` so that a crash leaves the old or the new file, never a torn one.

    ``durable``: also wait until it is on the disk (fsync of the file and its folder), so a power loss
    keeps it too; without, it survives the death of this process (the kernel's page cache outlives it)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with tmp.open("wb") as f:
        f.write(data)
        if durable:
            f.flush()
            os.fsync(f.fileno())
    os.replace(tmp, path)
    if durable:
        sync_folder(path.parent)


def sync_folder(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class SnapshotFile:
    """The supervisor's snapshot on disk, written without making the control path wait for the disk.

    :meth:`write` replaces the file atomically at once (a supervisor killed right after finds the new one)
    and hands the fsync to a thread of its own. Measured: at speed 4 with a CPU hog per core, one fsync of
    the snapshot took 560 ms of wall time, during which the supervisor, holding its lock, published nothing
    and braked with ``pose_lost``. Until the thread has synced, a power loss can lose the newest snapshot;
    :meth:`Supervisor.restore` fails closed on an older one (a running mission comes back braked and held,
    a latch stays latched), and an unreadable one stops the supervisor from starting.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.syncs = 0
        self.sync_errors = 0
        self.sync_max_s = 0.0
        self._pending = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._sync_loop, name="supervisor-fsync", daemon=True)
        self._thread.start()

    def write(self, data: bytes) -> None:
        write_atomic(self.path, data, durable=False)
        self._pending.set()

    def _sync_loop(self) -> None:
        while True:
            self._pending.wait()
            self._pending.clear()
            started = time.monotonic()
            try:
                fd = os.open(self.path, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
                sync_folder(self.path.parent)
                self.syncs += 1
            except OSError as exc:
                self.sync_errors += 1
                log.warning("snapshot %s not synced to disk: %s", self.path, exc)
            self.sync_max_s = max(self.sync_max_s, time.monotonic() - started)
            if self._closed and not self._pending.is_set():
                return

    def close(self, timeout_s: float = 5.0) -> None:
        """Sync what was written last, then stop the thread."""
        self._closed = True
        self._pending.set()
        self._thread.join(timeout_s)


def _key(stamp_s: float) -> int:
    return round(stamp_s * 1e6)


class SupervisorNode:
    def __init__(
        self, bus: Bus, settings: Settings, core: Supervisor, state_path: Path | None = None
    ) -> None:
        self.bus = bus
        self.core = core
        self.frame_s = core.params.T_s
        self.state_path = state_path
        self._snapshot = SnapshotFile(state_path) if state_path is not None else None
        mode, speed = settings.clock.mode, settings.clock.speed
        self.clock = guard_for(mode, speed)  # the robot's clock topic
        self.pose_clock = guard_for(mode, speed)  # the poses, the clock while no clock topic has been heard
        self.have_clock = False
        self.rejected: dict[str, int] = {}
        self.errors = 0
        self.robot_restarts = 0
        self._last_command: tuple[float, float, float, float] = (0.0, 0.0, 0.0, core.params.zeta_m)
        self._gate = CallbackGate(on_error=self._on_error)
        self._lock = self._gate.lock
        self.alive = AliveSet()
        self.poses: dict[int, PoseSample] = {}
        self.refs: dict[int, RefSample] = {}
        self.last_eval_s = -1.0
        self.first_clock_s: float | None = None  # staleness counts from here until the first evaluation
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

    def _reject(self, what: str, stamp_s: float, why: str, reason: str) -> None:
        """Count (here and in the bus's stats, as ``reason``) and log, rate-limited, a refused stamp."""
        key = f"{what}:{why}"
        self.rejected[key] = self.rejected.get(key, 0) + 1
        self.bus.stats.reject(what, reason)
        if self.rejected[key] == 1 or self.rejected[key] % 100 == 0:
            log.warning(
                "%s stamped %.3f s dropped (%s; robot clock %.3f s; %d so far)",
                what,
                stamp_s,
                why,
                self.robot_s,
                self.rejected[key],
            )

    def _plausible(self, what: str, stamp_s: float) -> bool:
        """Whether a pose or reference stamp fits the robot clock (see the module docstring)."""
        if self.have_clock:
            # The clock comes over another link than the poses and can lag them by a few frames under
            # load, so the window ahead grows with the wall time since the clock last advanced, at the
            # clock's own plausible rate: a far-future stamp is refused, a clock that lags is not.
            limit = self.clock.ahead_limit(time.monotonic()) - self.clock.slack_s
            if stamp_s > limit + AHEAD_PERIODS * self.frame_s + 1e-9:
                self._reject(what, stamp_s, "ahead of the robot clock", "future")
                return False
            return True
        if what != "pose":
            # Without a clock, the poses set the time; a reference may not run ahead of them either.
            if stamp_s > self.robot_s + AHEAD_PERIODS * self.frame_s + 1e-9:
                self._reject(what, stamp_s, "ahead of the poses", "future")
                return False
            return True
        verdict = self.pose_clock.check(stamp_s, 0, time.monotonic())
        if verdict == StampVerdict.FUTURE:
            self._reject(what, stamp_s, "implausibly far ahead", "future")
            return False
        if verdict == StampVerdict.OK and self.pose_clock.now_s is not None:
            self.robot_s = self.pose_clock.now_s
        return True

    def handle(self, item: Received) -> None:
        msg = item.msg
        if isinstance(msg, Pose):
            if not self._plausible("pose", msg.stamp_s):
                return
            self.poses[_key(msg.stamp_s)] = PoseSample(
                msg.x_m,
                msg.y_m,
                msg.theta_rad,
                msg.valid,
                msg.tracking.value,
                msg.resets,
                msg.corrections,
                msg.correction_m,
                msg.correction_rad,
            )
            self._try_pair(msg.stamp_s)
        elif isinstance(msg, Reference):
            if not self._plausible("reference", msg.stamp_s):
                return
            self.refs[_key(msg.stamp_s)] = RefSample(
                msg.v_mps,
                msg.omega_radps,
                msg.valid,
                msg.goal_reached,
                msg.mission_id,
                msg.goal_index,
                msg.attempt,
            )
            self._try_pair(msg.stamp_s)
        elif isinstance(msg, Clock):
            verdict = self.clock.check(msg.stamp_s, msg.epoch, time.monotonic())
            if verdict in (StampVerdict.BACKWARDS, StampVerdict.FUTURE):
                self._reject("clock", msg.stamp_s, verdict.value, verdict.value)
                return
            self.have_clock = True
            if verdict == StampVerdict.RESET:
                self._robot_restart(msg.stamp_s, msg.epoch)
            assert self.clock.now_s is not None
            self.robot_s = self.clock.now_s
            self._clock(msg.stamp_s)
        elif isinstance(msg, MissionGoal):
            self._operator(lambda: self.core.load_mission(msg, self.robot_s), msg.mission_id, "mission_goal")
        elif isinstance(msg, MissionControl):
            if msg.op == "hold":
                log.warning("operator hold (%s) for mission %r: %s", msg.code, msg.mission_id, msg.detail)
            self._operator(
                lambda: self.core.control(msg.op, msg.mission_id, self.robot_s, msg.code, msg.detail),
                msg.mission_id,
                msg.op,
            )

    def _robot_restart(self, stamp_s: float, epoch: int) -> None:
        """Robot time started over: nothing stamped in the old session may pair or count any more."""
        self.robot_restarts += 1
        log.warning("robot restarted (epoch %d, time %.2f s): frames cleared, brake and hold", epoch, stamp_s)
        self.poses.clear()
        self.refs.clear()
        self.last_eval_s = -1.0
        self.first_clock_s = None
        self.robot_s = stamp_s
        self.core.robot_restarted(stamp_s)
        self._publish(self.core.flush(), stamp_s, command=False)

    def _on_error(self, item: Received, exc: Exception) -> None:
        """The core raised: tell it (it brakes, latched), and publish a Brake command whatever happens."""
        self.errors += 1
        stamp = max(self.robot_s, 0.0)
        try:
            self.core.internal_fault(stamp, f"{type(exc).__name__}: {exc}")
            self._publish(self.core.flush(), stamp, command=False)
        finally:
            self._fallback_brake(stamp)

    def _fallback_brake(self, stamp_s: float) -> None:
        """The paper's braking profile from the last command published, computed here, not by the core."""
        p = self.core.params
        v, w, E, O = self._last_command
        v = math.copysign(max(0.0, abs(v) - p.a_v_b_mps2 * p.T_s), v) if v else 0.0
        w = math.copysign(max(0.0, abs(w) - p.a_omega_b_radps2 * p.T_s), w) if w else 0.0
        self._last_command = (v, w, E, O)
        self._pub_cmd.put(Command(stamp_s=stamp_s, v_mps=v, omega_radps=w, E_m=E, O_m=O, mode=Mode.BRAKE))

    def persist(self) -> None:
        """Write the core's snapshot (atomically; synced to disk beside the control path, see
        :class:`SnapshotFile`) where a restarted supervisor finds it."""
        if self._snapshot is None:
            return
        self._snapshot.write(json.dumps(self.core.snapshot()).encode())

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
                    reason=Reason(f"{what}_rejected"),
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
        if self.first_clock_s is None:
            self.first_clock_s = stamp_s
        # Stale: nothing evaluated for T_lost. Before the first evaluation it counts from the first clock: a
        # planner that is up (its token present) but never answers leaves every pose unpaired, and that
        # must brake too, not wait for the goal's time budget. (Evaluated every T_lost + T_s, not every
        # frame: pairs lag the clock by a hop or two and must still get through after a stale evaluation.)
        since = self.last_eval_s if self.last_eval_s >= 0 else self.first_clock_s
        stale = stamp_s - since > self.core.params.T_lost_s + self.frame_s
        if (missing and self.core.target.active) or stale:
            # The newest pose that waits for its reference goes in: what is missing is then the reference
            # (reference_stale), not the pose.
            k = _key(stamp_s)
            waiting = [s for s in self.poses if s <= k]
            pose = self.poses[max(waiting)] if waiting else None
            self._evaluate(stamp_s, pose, None, missing)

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
        if d.transitions or d.goals or d.target_changed:
            # Before anything goes out: what was decided survives a crash right after it.
            self.persist()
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
            self._last_command = (d.v_mps, d.omega_radps, d.E_m, d.O_m)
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
            heading_rad=t.heading_rad,
            heading_tol_rad=t.heading_tol_rad,
            attempt=t.attempt,
            planner=t.planner,
        )

    def _state(self, stamp_s: float) -> SupervisorState:
        c = self.core
        return SupervisorState(
            stamp_s=stamp_s,
            mode=c.mode,
            reason=c.reason,
            rho=c.E_m / c.O_m,
            E_m=c.E_m,
            O_m=c.O_m,
            latched=c.latched,
            mission_id=c.mission.mission_id if c.mission else "",
            goal_index=c.goal_index,
            goals_done=c.goals_done,
            active_goal=self._active_goal(stamp_s, c.target),
            circle_x_m=c.segment.center[0] if c.segment is not None else 0.0,
            circle_y_m=c.segment.center[1] if c.segment is not None else 0.0,
            rho_warn=c.params.rho_warn,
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
        if self._snapshot is not None:
            self._snapshot.close()
