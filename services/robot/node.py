"""The robot service: the simulated robot on the bus, in real-time or lockstep mode (BRIEF section 4).

Contract
--------
| key | direction | model | rate |
|---|---|---|---|
| goalreach/<id>/wheel_state | out | WheelState | every control tick (100 Hz robot time) |
| goalreach/<id>/truth | out | Truth | every frame tick (20 Hz robot time) |
| goalreach/<id>/fault_event | out | FaultEvent | when a wheel fault is armed, applied or cleared |
| goalreach/<id>/wheel_cmd | in | WheelCmd | answers wheel_state |
| goalreach/<id>/fault | in | Fault | wheel_stuck, wheel_power_loss, clear |
| goalreach/<id>/goal_event | in | GoalEvent | for at_goal fault triggers |
| goalreach/<id>/alive/robot | token | | while running |

Real-time: the robot advances one tick every ``control_dt / speed`` wall seconds with the latest command.
Lockstep: it publishes the state of tick k and advances only when the wheel command answering tick k has
arrived, or after ``lockstep_timeout_s`` of wall time (a dead controller cannot freeze time; the watchdog
then brakes, in robot time). While a service of ``wait_for`` is missing, lockstep time stands still.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

from services.robot.core import SimRobot, WheelObservation
from shared.bus import AliveSet, Bus, Inbox, Received
from shared.faults import ActiveFault, FaultSchedule
from shared.keys import Topic
from shared.messages import (
    WHEEL_FAULTS,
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


@dataclass
class RobotNodeStats:
    ticks: int = 0
    lockstep_timeouts: int = 0
    commands: int = 0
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
        self.inbox = Inbox()
        self.alive = AliveSet()
        self.faults = FaultSchedule(WHEEL_FAULTS)
        self.stats = RobotNodeStats()
        self._pub_state = bus.publisher(Topic.WHEEL_STATE)
        self._pub_truth = bus.publisher(Topic.TRUTH)
        self._pub_fault_event = bus.publisher(Topic.FAULT_EVENT)
        bus.subscribe_into(self.inbox, Topic.WHEEL_CMD, Topic.FAULT, Topic.GOAL_EVENT)
        bus.watch_alive(self._on_alive)
        bus.serve_ping()
        bus.declare_alive()

    def _on_alive(self, robot_id: str, service: str, alive: bool) -> None:
        self.alive.update(robot_id, service, alive)
        # Wake the loop so a lockstep wait notices a controller that went away.
        self.inbox.push(None)

    # -- message handling --------------------------------------------------------------------------

    def _handle(self, item: Received | None) -> bool:
        """Apply one inbox item; True when it is the wheel command answering the current tick."""
        if item is None:
            return False
        msg = item.msg
        if isinstance(msg, WheelCmd):
            self.robot.command(msg.u)
            self.stats.commands += 1
            return abs(msg.stamp_s - self.robot.time_s) < STAMP_TOL_S
        if isinstance(msg, Fault):
            if self.faults.add(msg):
                self._fault_event(msg, "armed")
        elif isinstance(msg, GoalEvent) and msg.status == GoalStatus.REACHED and not msg.is_safe_site:
            self.faults.goal_reached(msg.goal_index, msg.mission_id)
        return False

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
            "fault %s %s on wheel %s at %.2f s",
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
            )
        )

    # -- main loop ---------------------------------------------------------------------------------

    def _controllers_ready(self) -> bool:
        return self.wait_for <= self.alive.services(self.bus.robot_id)

    def run(self, stop: threading.Event, max_ticks: int | None = None) -> RobotNodeStats:
        """Run until ``stop`` is set (or ``max_ticks`` ticks have passed)."""
        period_s = self.robot.params.control_dt_s / self.settings.clock.speed
        timeout_s = self.settings.clock.lockstep_timeout_s
        started = time.monotonic()
        next_wall = started
        if self.lockstep:
            self._wait_ready(stop)
        obs = self.robot.observe()
        self._apply_faults()
        self._publish(obs)
        while not stop.is_set() and (max_ticks is None or self.stats.ticks < max_ticks):
            if self.lockstep:
                waited = time.monotonic()
                answered = False
                deadline = waited + timeout_s
                while not answered and not stop.is_set():
                    left = deadline - time.monotonic()
                    if left <= 0:
                        self.stats.lockstep_timeouts += 1
                        break
                    answered = self._handle(self.inbox.get(left))
                    if not answered and not self._controllers_ready():
                        self._wait_ready(stop)
                        deadline = time.monotonic() + timeout_s
                self.stats.waits_s.append(time.monotonic() - waited)
                self._drain()
            else:
                next_wall += period_s
                while True:
                    left = next_wall - time.monotonic()
                    if left <= 0:
                        break
                    self._handle(self.inbox.get(left))
                self._drain()
                if time.monotonic() - next_wall > 50 * period_s:
                    log.warning(
                        "real-time loop fell %.2f s behind; resynchronising", time.monotonic() - next_wall
                    )
                    next_wall = time.monotonic()
            obs = self.robot.tick()
            self.stats.ticks += 1
            self._apply_faults()
            self._publish(obs)
        self.stats.wall_s = time.monotonic() - started
        if self.lockstep and len(self.stats.waits_s) > 10:
            self._log_waits()
        return self.stats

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

    def _drain(self) -> None:
        while (item := self.inbox.get(0.0)) is not None:
            self._handle(item)

    def _wait_ready(self, stop: threading.Event) -> None:
        """Lockstep: hold robot time until every service of ``wait_for`` is alive."""
        if self._controllers_ready():
            return
        log.info("lockstep: robot time holds until %s are alive", ", ".join(sorted(self.wait_for)))
        while not stop.is_set() and not self._controllers_ready():
            self._handle(self.inbox.get(0.1))
        log.info("lockstep: running")
