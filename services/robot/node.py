"""The robot service: the simulated robot on the bus, in real-time or lockstep mode (BRIEF section 4).

Contract
--------
| key | direction | model | rate |
|---|---|---|---|
| goalreach/<id>/wheel_state | out | WheelState | every control tick (100 Hz robot time) |
| goalreach/<id>/truth | out | Truth | every frame tick (20 Hz robot time) |
| goalreach/<id>/clock | out | Clock | every frame tick, after the wheel state |
| goalreach/<id>/fault_event | out | FaultEvent | when a wheel fault is armed, applied or cleared |
| goalreach/<id>/wheel_cmd | in | WheelCmd | answers wheel_state |
| goalreach/<id>/fault | in | Fault | wheel_stuck, wheel_power_loss, clear |
| goalreach/<id>/goal_event | in | GoalEvent | for at_goal fault triggers |
| goalreach/<id>/alive/robot | token | | while running |

Real-time: the robot advances one tick every ``control_dt / speed`` wall seconds with the latest command.
Lockstep: it publishes the state of tick k and advances only when the wheel command answering tick k has
arrived, or after ``lockstep_timeout_s`` of wall time (a dead controller cannot freeze time; the watchdog
then brakes, in robot time). While a service of ``wait_for`` is missing, lockstep time stands still.

Fail safe: a wheel command is applied (and feeds the watchdog) only if it answers a wheel state this robot
published in the last ``CMD_MAX_AGE_S`` of robot time (its stamp is on the tick grid, not in the future,
not older): a stale, replayed or far-future command is dropped and counted, so the watchdog (0.2 s of robot
time without an applied command) stops the drives whatever else is on the bus. Every start draws a new
``epoch`` (a session id carried by wheel state, truth and clock), so consumers tell a restart (time starts
over with a new epoch) from a bogus stamp.

Threads: incoming messages are applied in the Zenoh callbacks, under one lock; in lockstep the callback of
the answering wheel command advances the robot and publishes the next state itself, so a lockstep tick
costs no thread wake-up in this process. The main thread (``run``) paces real time, and in lockstep only
enforces the timeout and the hold while a controller is missing.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from dataclasses import dataclass, field

from services.robot.core import SimRobot, WheelObservation
from shared.bus import AliveSet, Bus, CallbackGate, Received
from shared.faults import ActiveFault, FaultSchedule
from shared.keys import Topic
from shared.messages import (
    WHEEL_FAULTS,
    Clock,
    Fault,
    FaultEvent,
    GoalEvent,
    GoalStatus,
    Truth,
    WheelCmd,
    WheelState,
)
from shared.settings import Settings

log = logging.getLogger(__name__)
STAMP_TOL_S = 1e-6
# A wheel command answering a state older than this is not applied: half the watchdog period, so a
# controller that falls this far behind is treated like one that stopped answering (decision, README).
CMD_MAX_AGE_S = 0.1
# The log line of a watchdog trip and of a real-time loop that dropped its backlog (counted by experiments).
WATCHDOG_LINE = "command watchdog tripped"
RESYNC_LINE = "resynchronising"
# Ticks a real-time loop may fall behind the wall clock before it drops the backlog (0.5 s at 100 Hz).
RESYNC_TICKS = 50


@dataclass
class RobotNodeStats:
    ticks: int = 0
    lockstep_timeouts: int = 0
    commands: int = 0
    commands_rejected: int = 0  # stale, future or off-grid wheel commands, not applied
    watchdog_trips: int = 0  # rising edges of the command watchdog
    errors: int = 0
    wall_s: float = 0.0
    waits_s: list[float] = field(default_factory=list)


class RobotNode:
    """Wires a :class:`SimRobot` to the bus."""

    def __init__(
        self, bus: Bus, settings: Settings, robot: SimRobot, wait_for: set[str] | None = None
    ) -> None:
        self.bus = bus
        self.settings = settings
        self.robot = robot
        self.lockstep = settings.clock.mode == "lockstep"
        self.wait_for = wait_for if wait_for is not None else {"actuator"}
        self.alive = AliveSet()
        self.faults = FaultSchedule(WHEEL_FAULTS)
        self.stats = RobotNodeStats()
        # A session id, new at every start (not a decision input: no seed). 0 means "unknown": avoid it.
        self.epoch = secrets.randbelow(2**62) + 1
        self._gate = CallbackGate(on_error=self._on_error)
        self._lock = self._gate.lock
        # Lockstep state, guarded by the lock: whether the callbacks may advance time now, the tick budget,
        # and when the state being answered was published.
        self._advancing = False
        self._answered = False  # the current tick's answer came while time could not advance
        self._max_ticks: int | None = None
        self._published_at = 0.0
        self._watchdog_on = False
        self._pub_state = bus.publisher(Topic.WHEEL_STATE)
        self._pub_truth = bus.publisher(Topic.TRUTH)
        self._pub_clock = bus.publisher(Topic.CLOCK)
        self._pub_fault_event = bus.publisher(Topic.FAULT_EVENT)
        for topic in (Topic.WHEEL_CMD, Topic.FAULT, Topic.GOAL_EVENT):
            bus.subscribe(topic, self._gate.wrap(self._receive))
        bus.watch_alive(self._on_alive)
        bus.serve_ping()
        bus.declare_alive()

    def _on_alive(self, robot_id: str, service: str, alive: bool) -> None:
        self.alive.update(robot_id, service, alive)
        with self._lock:
            # Wake the loop so a lockstep wait notices a controller that went away (or came back).
            self._lock.notify()

    # -- message handling (Zenoh callback threads, under the lock) --------------------------------------

    def _receive(self, item: Received) -> None:
        if self._handle(item):
            if self._advancing:
                self._advance(answered=True)
            else:
                self._answered = True

    def _handle(self, item: Received) -> bool:
        """Apply one message; True when it is the wheel command answering the current tick."""
        msg = item.msg
        if isinstance(msg, WheelCmd):
            if not self._answers_recent_state(msg.stamp_s):
                self.stats.commands_rejected += 1
                self.bus.stats.reject(Topic.WHEEL_CMD.value, "unanswered")
                if self.stats.commands_rejected == 1 or self.stats.commands_rejected % 1000 == 0:
                    log.warning(
                        "%s: wheel command stamped %.3f s at robot time %.3f s not applied (%d so far)",
                        self.bus.robot_id,
                        msg.stamp_s,
                        self.robot.time_s,
                        self.stats.commands_rejected,
                    )
                return False
            self.robot.command(msg.u)
            self.stats.commands += 1
            return abs(msg.stamp_s - self.robot.time_s) < STAMP_TOL_S
        if isinstance(msg, Fault):
            if self.faults.add(msg):
                self._fault_event(msg, "armed")
        elif isinstance(msg, GoalEvent) and msg.status == GoalStatus.REACHED and not msg.is_safe_site:
            self.faults.goal_reached(msg.goal_index, msg.mission_id)
        return False

    def _answers_recent_state(self, stamp_s: float) -> bool:
        """Whether ``stamp_s`` is the stamp of a wheel state published within ``CMD_MAX_AGE_S``."""
        now = self.robot.time_s
        if not now - CMD_MAX_AGE_S - STAMP_TOL_S <= stamp_s <= now + STAMP_TOL_S:
            return False
        dt = self.robot.params.control_dt_s
        return abs(stamp_s / dt - round(stamp_s / dt)) < 1e-6 / dt

    def _on_error(self, item: Received, exc: Exception) -> None:
        # Nothing to publish: a command that could not be applied is simply not applied, and the
        # watchdog stops the drives if none can be.
        self.stats.errors += 1

    def _fault_event(self, fault: Fault, action: str) -> None:
        self._pub_fault_event.put(
            FaultEvent(
                stamp_s=self.robot.time_s,
                fault_id=fault.fault_id,
                kind=fault.kind,
                action=action,
                service="robot",
            )
        )

    def _apply_faults(self) -> None:
        applied, cleared = self.faults.update(self.robot.time_s)
        for entry in cleared:
            self._set_fault(entry, False)
        for entry in applied:
            self._set_fault(entry, True)

    def _set_fault(self, entry: ActiveFault, active: bool) -> None:
        fault = entry.fault
        if fault.wheel is not None:
            self.robot.set_fault(fault.kind.value, fault.wheel, active)
        log.warning(
            "%s: fault %s %s on wheel %s at %.2f s",
            self.bus.robot_id,
            fault.kind.value,
            "applied" if active else "cleared",
            fault.wheel,
            self.robot.time_s,
        )
        self._fault_event(fault, "applied" if active else "cleared")

    # -- publishing --------------------------------------------------------------------------------

    def _publish(self, obs: WheelObservation) -> None:
        # On a camera frame the truth goes first: it starts the frame's chain (localization -> planner ->
        # supervisor -> actuator) that the answer to this wheel state waits for in lockstep.
        if self.robot.is_frame_tick:
            t = self.robot.truth()
            self._pub_truth.put(
                Truth(
                    stamp_s=obs.stamp_s,
                    seq=obs.tick // self.robot.params.ticks_per_frame,
                    x_m=t.x_m,
                    y_m=t.y_m,
                    theta_rad=t.theta_rad,
                    v_mps=t.v_mps,
                    omega_radps=t.omega_radps,
                    epoch=self.epoch,
                )
            )
        self._pub_state.put(
            WheelState(
                stamp_s=obs.stamp_s,
                seq=obs.tick,
                wheel_speed_mps=list(obs.wheel_speed_mps),
                drive_pressure_pa=list(obs.drive_pressure_pa),
                watchdog_tripped=obs.watchdog_tripped,
                lockstep=self.lockstep,
                epoch=self.epoch,
            )
        )
        if self.robot.is_frame_tick:
            frame = obs.tick // self.robot.params.ticks_per_frame
            self._pub_clock.put(
                Clock(stamp_s=obs.stamp_s, seq=frame, lockstep=self.lockstep, epoch=self.epoch)
            )

    # -- main loop ---------------------------------------------------------------------------------

    def _controllers_ready(self) -> bool:
        return self.wait_for <= self.alive.services(self.bus.robot_id)

    def _done(self, stop: threading.Event) -> bool:
        return stop.is_set() or self._ticks_done()

    def _advance(self, answered: bool) -> None:
        """One tick: physics, faults, and the next state on the bus (the caller holds the lock)."""
        if self.lockstep:
            self.stats.waits_s.append(time.monotonic() - self._published_at)
            if not answered:
                self.stats.lockstep_timeouts += 1
        self._answered = False
        obs = self.robot.tick()
        self.stats.ticks += 1
        if obs.watchdog_tripped and not self._watchdog_on:
            self.stats.watchdog_trips += 1
            # One line per trip (a rising edge), so a run's log counts them (experiment fleet).
            log.warning(
                "%s: %s at %.2f s robot time (no wheel command for %.2f s)",
                self.bus.robot_id,
                WATCHDOG_LINE,
                self.robot.time_s,
                self.robot.params.watchdog_s,
            )
        self._watchdog_on = obs.watchdog_tripped
        self._apply_faults()
        self._publish(obs)
        self._published_at = time.monotonic()
        if self._ticks_done():
            self._advancing = False
            self._lock.notify()

    def run(self, stop: threading.Event, max_ticks: int | None = None) -> RobotNodeStats:
        """Run until ``stop`` is set (or ``max_ticks`` ticks have passed)."""
        started = time.monotonic()
        with self._lock:
            self._max_ticks = max_ticks
            if self.lockstep:
                self._run_lockstep(stop)
                self._advancing = False
        if not self.lockstep:
            run_realtime([self], stop, self.settings.clock.speed)
        self.stats.wall_s = time.monotonic() - started
        if self.lockstep and len(self.stats.waits_s) > 10:
            self._log_waits()
        return self.stats

    def _run_lockstep(self, stop: threading.Event) -> None:
        """The callbacks advance time; this thread times out silent controllers and holds for absent ones."""
        timeout_s = self.settings.clock.lockstep_timeout_s
        self._wait_ready(stop)
        obs = self.robot.observe()
        self._apply_faults()
        self._publish(obs)
        self._published_at = time.monotonic()
        self._advancing = True
        if self._answered:
            self._advance(answered=True)
        while not self._done(stop):
            if not self._controllers_ready():
                self._advancing = False
                self._wait_ready(stop)
                # Time stood still; the wait for the current tick's answer starts over.
                self._published_at = time.monotonic()
                self._advancing = True
                if self._answered:
                    self._advance(answered=True)
                continue
            left = self._published_at + timeout_s - time.monotonic()
            if left <= 0:
                self._advance(answered=False)
                continue
            self._lock.wait(min(left, 0.1))

    def start_realtime(self) -> None:
        """Publish the first state (tick 0) of a real-time run."""
        with self._lock:
            obs = self.robot.observe()
            self._apply_faults()
            self._publish(obs)

    def tick_realtime(self) -> bool:
        """One real-time tick with the latest command; False once this node has run its ``max_ticks``."""
        with self._lock:
            if self._ticks_done():
                return False
            self._advance(answered=True)
            return not self._ticks_done()

    def _ticks_done(self) -> bool:
        return self._max_ticks is not None and self.stats.ticks >= self._max_ticks

    def _log_waits(self) -> None:
        """Where lockstep wall time goes: the answer wait of camera-frame ticks against the others."""
        frame = self.robot.params.ticks_per_frame
        waits = self.stats.waits_s
        on = sorted(w for i, w in enumerate(waits) if i % frame == 0)
        off = sorted(w for i, w in enumerate(waits) if i % frame != 0)
        log.info(
            "lockstep: %d ticks in %.1f s wall; median answer wait %.3f ms (frame ticks %.3f, others %.3f)",
            len(waits),
            self.stats.wall_s,
            1e3 * sorted(waits)[len(waits) // 2],
            1e3 * on[len(on) // 2] if on else float("nan"),
            1e3 * off[len(off) // 2] if off else float("nan"),
        )

    def _wait_ready(self, stop: threading.Event) -> None:
        """Lockstep: hold robot time until every service of ``wait_for`` is alive (the caller holds the
        lock; messages keep being applied by the callbacks meanwhile)."""
        if self._controllers_ready():
            return
        log.info("lockstep: robot time holds until %s are alive", ", ".join(sorted(self.wait_for)))
        while not stop.is_set() and not self._controllers_ready():
            self._lock.wait(0.1)
        log.info("lockstep: running")


def run_realtime(nodes: list[RobotNode], stop: threading.Event, speed: float) -> None:
    """Advance every node one tick every ``control_dt / speed`` wall seconds, from this one thread.

    One robot or many (:mod:`services.robot.fleet`, one process simulating several robots): a single
    pacing thread ticks them all in turn, so one wake-up per period serves every robot and their wheel
    states leave together (Zenoh batches puts that meet in a link's queue). Each node still holds its own
    lock, watchdog, faults and keys: nothing of one robot's tick depends on another's. The loop ends when
    ``stop`` is set or every node has run its ``max_ticks``.
    """
    if not nodes:
        return
    period_s = nodes[0].robot.params.control_dt_s / speed
    next_wall = time.monotonic()
    for node in nodes:
        node.start_realtime()
    live = list(nodes)
    while live and not stop.is_set():
        next_wall += period_s
        left = next_wall - time.monotonic()
        if left > 0 and stop.wait(left):
            break
        behind = time.monotonic() - next_wall
        if behind > RESYNC_TICKS * period_s:
            log.warning(
                "real-time loop fell %.2f s behind; %s (%s)",
                behind,
                RESYNC_LINE,
                ", ".join(n.bus.robot_id for n in live),
            )
            next_wall = time.monotonic()
        live = [node for node in live if node.tick_realtime()]
