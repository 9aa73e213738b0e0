"""The actuator service: the feedforward + RAC core on the bus, in real-time or lockstep mode.

Contract
--------
| key | direction | model | rate |
|---|---|---|---|
| goalreach/<id>/command | in | Command (v, omega, E, O, mode) | 20 Hz, from the supervisor |
| goalreach/<id>/wheel_state | in | WheelState | 100 Hz, from the robot |
| goalreach/<id>/wheel_cmd | out | WheelCmd (u[4] + ActuatorTelemetry) | one per wheel state, same stamp |
| goalreach/<id>/telemetry | out | Telemetry | every 5th wheel state (20 Hz) |
| goalreach/<id>/alive/actuator | token | | while running |

Settings: the common ``GOALREACH_*`` settings (robot id, bus, clock mode, lockstep timeout, profile); the
maps come from ``services/actuator/artifacts`` unless ``--maps`` names another directory.

Behaviour: every wheel state is answered by exactly one wheel command carrying the same ``stamp_s``. What
is applied comes from :class:`services.actuator.guard.CommandGuard`: the supervisor's latest command while it
is fresh (at most 3 T_s old in robot time), the paper's bounded deceleration once it is stale, never a
command older than that; before any command the wheels are held still (v_d = 0, no barrier term). Wheel
states are checked against the robot clock (:class:`shared.stamps.StampGuard`): one that goes backwards or
jumps far ahead is dropped, and a new robot epoch (a robot restart) resets the law and forgets the command.
An exception of the core is caught, counted, and answered with neutral drive commands (u = 0).

Lockstep (the wheel state says so, or ``clock.mode == "lockstep"``): at a camera-frame tick (a stamp that
is a multiple of the supervisor period T_s = 0.05 s), if a ``supervisor`` token is alive, the answer
waits (at most half of ``lockstep_timeout_s`` of wall time, so that it still reaches the robot before the
robot's own timeout) for a command stamped at or after that tick, so the reference derived from that frame
is the one applied; otherwise it answers at once. Real-time: it answers at once with the latest command.
Malformed messages never get here (the bus layer drops them).

Threads: wheel states and commands are handled in the Zenoh callbacks themselves, under one lock, and the
answer is published from there: a hand-off to a worker thread cost a thread wake-up on every tick of the
100 Hz loop, the largest part of the actuator's share of a lockstep tick after the transport itself. A
callback never blocks: a frame-tick state that must wait for its command is parked, and the command's
callback (or the supervisor's liveliness going away) answers it. The worker thread (``run``) only enforces
the wait's timeout.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

from services.actuator.core import ActuatorCore, ActuatorTick
from services.actuator.guard import CommandGuard, GuardedCommand, GuardStatus
from shared.bus import AliveSet, Bus, CallbackGate, Received
from shared.geometry import sides_to_body
from shared.keys import Topic
from shared.messages import N_WHEELS, ActuatorTelemetry, Command, Telemetry, WheelCmd, WheelState
from shared.settings import Settings
from shared.stamps import StampVerdict, guard_for

log = logging.getLogger(__name__)
STAMP_TOL_S = 1e-6
TELEMETRY_EVERY = 5


@dataclass
class ActuatorNodeStats:
    ticks: int = 0
    commands: int = 0
    lockstep_waits: int = 0
    lockstep_timeouts: int = 0
    stale_ticks: int = 0  # wheel states answered with the actuator's own brake
    states_rejected: int = 0  # wheel states whose stamp went backwards or far ahead
    robot_restarts: int = 0
    errors: int = 0  # core exceptions answered with neutral commands
    watchdog_resets: int = 0  # applied commands forgotten because the robot's watchdog had tripped


def is_frame_tick(stamp_s: float, period_s: float) -> bool:
    k = round(stamp_s / period_s)
    return abs(stamp_s - k * period_s) < STAMP_TOL_S


class ActuatorNode:
    """Wires an :class:`ActuatorCore` to the bus."""

    def __init__(self, bus: Bus, settings: Settings, core: ActuatorCore) -> None:
        self.bus = bus
        self.settings = settings
        self.core = core
        self.frame_period_s = core.params.supervisor.T_s
        self.alive = AliveSet()
        self.stats = ActuatorNodeStats()
        self.command: Command | None = None
        self.guard = CommandGuard(core.params.supervisor)
        self.clock = guard_for(settings.clock.mode, settings.clock.speed)
        self._gate = CallbackGate(on_error=self._on_error)
        self._lock = self._gate.lock
        # A frame-tick wheel state waiting for its command, and the wall time it stops waiting.
        self._parked: WheelState | None = None
        self._parked_until = 0.0
        self._fresh_before = True
        self._counting_ticks = False  # run() with max_ticks: wake it at every answered tick
        self._watchdog_tripped = False  # the robot's flag in the last wheel state
        self._pub_cmd = bus.publisher(Topic.WHEEL_CMD)
        self._pub_telemetry = bus.publisher(Topic.TELEMETRY)
        bus.subscribe(Topic.COMMAND, self._gate.wrap(self.handle))
        bus.subscribe(Topic.WHEEL_STATE, self._gate.wrap(self.handle))
        bus.watch_alive(self._on_alive)
        bus.declare_alive()

    def _on_alive(self, robot_id: str, service: str, alive: bool) -> None:
        self.alive.update(robot_id, service, alive)
        with self._lock:
            if service == "supervisor" and not alive and robot_id == self.bus.robot_id:
                log.warning("the supervisor left: braking with the bounded deceleration")
                self.guard.expire()
            # A parked state stops waiting for a supervisor that went away.
            if self._parked is not None and not self._supervisor_alive():
                self._release_parked()

    def _supervisor_alive(self) -> bool:
        return self.alive.is_alive(self.bus.robot_id, "supervisor")

    # -- message handling (Zenoh callback threads, under the lock) --------------------------------------

    def handle(self, item: Received) -> None:
        """Apply one message (a command, or a wheel state to answer); the caller holds the lock."""
        msg = item.msg
        if isinstance(msg, Command):
            if not self._apply_command(msg):
                return
            parked = self._parked
            if parked is not None and msg.stamp_s >= parked.stamp_s - STAMP_TOL_S:
                self._parked = None
                self._answer(parked)
        elif isinstance(msg, WheelState):
            verdict = self.clock.check(msg.stamp_s, msg.epoch, time.monotonic())
            if verdict in (StampVerdict.BACKWARDS, StampVerdict.FUTURE):
                self.stats.states_rejected += 1
                self.bus.reject(
                    Topic.WHEEL_STATE,
                    verdict.value,
                    f"wheel state at {msg.stamp_s:.3f} s: {verdict.value} of robot time",
                )
                return
            if verdict == StampVerdict.RESET:
                # A new robot session: nothing of the old one may reach the new robot.
                self.stats.robot_restarts += 1
                log.warning("robot restarted (epoch %d): law reset, command forgotten", msg.epoch)
                self._parked = None
                self.core.reset()
                self.guard.reset()
                self.command = None
            tripped, self._watchdog_tripped = (
                msg.watchdog_tripped and not self._watchdog_tripped,
                msg.watchdog_tripped,
            )
            if tripped and self.guard.applied is not None:
                # The robot's watchdog stopped the drives: nothing we applied reached it for 0.2 s. A brake
                # ramping down from our last applied command would drive the stopped robot back up; hold
                # still until a fresh command instead (guard module docstring). Once per trip: the flag
                # stays up for a few states after our next answer.
                self.stats.watchdog_resets += 1
                log.warning(
                    "the robot's watchdog stopped the drives at %.2f s: applied command forgotten",
                    msg.stamp_s,
                )
                self.guard.reset()
                self.command = None
            if self._parked is not None:
                # The robot moved on without our answer (its own timeout): answer the parked state late
                # rather than never, with the latest command.
                self.stats.lockstep_timeouts += 1
                self._release_parked()
            if self._needs_fresh_command(msg):
                self.stats.lockstep_waits += 1
                self._parked = msg
                # Half the robot's own lockstep timeout: a late answer still reaches the robot before it
                # gives up on this tick, so a silent supervisor slows time down instead of desynchronizing
                # it.
                self._parked_until = time.monotonic() + 0.5 * self.settings.clock.lockstep_timeout_s
                self._lock.notify()
            else:
                self._answer(msg)

    def _apply_command(self, cmd: Command) -> bool:
        taken = self.guard.offer(
            GuardedCommand(cmd.stamp_s, cmd.v_mps, cmd.omega_radps, cmd.E_m, cmd.O_m, cmd.mode)
        )
        if taken:
            self.command = cmd
            self.stats.commands += 1
        return taken

    def _release_parked(self) -> None:
        parked, self._parked = self._parked, None
        if parked is not None:
            self._answer(parked)

    def _needs_fresh_command(self, state: WheelState) -> bool:
        lockstep = state.lockstep or self.settings.clock.mode == "lockstep"
        if not lockstep or not is_frame_tick(state.stamp_s, self.frame_period_s):
            return False
        if self.command is not None and self.command.stamp_s >= state.stamp_s - STAMP_TOL_S:
            return False
        return self._supervisor_alive()

    def _answer(self, state: WheelState) -> None:
        applied = self.guard.at(state.stamp_s)
        if applied.status == GuardStatus.STALE:
            if self.stats.stale_ticks == 0 or self._fresh_before:
                log.warning(
                    "no fresh command at %.2f s (last %s): braking with the bounded deceleration",
                    state.stamp_s,
                    f"{self.command.stamp_s:.2f} s" if self.command is not None else "none",
                )
            self.stats.stale_ticks += 1
        self._fresh_before = applied.status != GuardStatus.STALE
        if applied.E_m is not None and applied.O_m is not None:
            self.core.set_command(applied.v_mps, applied.omega_radps, applied.E_m, applied.O_m)
        elif applied.status != GuardStatus.IDLE or self.core.E_m is not None:
            self.core.hold()
        out = self.core.tick(state.wheel_speed_mps)
        self._publish(state, out)
        if self._counting_ticks:
            # Only a run() that counts ticks needs waking: waking it at every 100 Hz tick is a thread
            # switch and a GIL hand-off per tick for nothing (py-spy showed it in a fleet run's samples).
            self._lock.notify()

    def _on_error(self, item: Received, exc: Exception) -> None:
        """The core raised: answer a wheel state with neutral drives (the hydrostatic drive holds), so the
        robot is never left with the last command; a later fresh command takes over again."""
        self.stats.errors += 1
        msg = item.msg
        if isinstance(msg, WheelState):
            self._pub_cmd.put(WheelCmd(stamp_s=msg.stamp_s, u=[0.0] * N_WHEELS))

    def _publish(self, state: WheelState, out: ActuatorTick) -> None:
        # Built with validation as every message is (a non-finite output fails here and the gate answers
        # with neutral drives), numbered with the publisher's next sequence number so that its put need not
        # copy the message to number it (the node's lock serializes every put of these publishers).
        u = out.u
        telemetry = ActuatorTelemetry(
            v_d_mps=out.v_d,
            e_mps=out.e,
            u_ff=out.u_ff,
            u_fb=out.u_fb,
            chi_hat=out.chi_hat,
            barrier_saturated=out.barrier_saturated,
        )
        pub_cmd = self._pub_cmd
        pub_cmd.put(WheelCmd(stamp_s=state.stamp_s, seq=pub_cmd.next_seq, u=u, telemetry=telemetry))
        if self.stats.ticks % TELEMETRY_EVERY == 0:
            speeds = state.wheel_speed_mps
            track = self.core.track_m
            v_meas, w_meas = sides_to_body(
                0.5 * (speeds[0] + speeds[2]), 0.5 * (speeds[1] + speeds[3]), track
            )
            cmd = self.command
            pub_telemetry = self._pub_telemetry
            pub_telemetry.put(
                Telemetry(
                    stamp_s=state.stamp_s,
                    seq=pub_telemetry.next_seq,
                    v_ref_mps=cmd.v_mps if cmd is not None else 0.0,
                    omega_ref_radps=cmd.omega_radps if cmd is not None else 0.0,
                    v_meas_mps=v_meas,
                    omega_meas_radps=w_meas,
                    wheel_speed_mps=list(speeds),
                    u=u,
                    chi_hat=telemetry.chi_hat,
                )
            )
        self.stats.ticks += 1

    # -- main loop ---------------------------------------------------------------------------------

    def run(self, stop: threading.Event, max_ticks: int | None = None) -> ActuatorNodeStats:
        """Enforce the lockstep wait's timeout until ``stop`` is set (or ``max_ticks`` were answered)."""
        with self._lock:
            self._counting_ticks = max_ticks is not None
            try:
                while not stop.is_set() and (max_ticks is None or self.stats.ticks < max_ticks):
                    wait_s = 0.2
                    if self._parked is not None:
                        left = self._parked_until - time.monotonic()
                        if left <= 0:
                            self.stats.lockstep_timeouts += 1
                            log.warning(
                                "lockstep: no command for the frame at %.2f s within the timeout",
                                self._parked.stamp_s,
                            )
                            self._release_parked()
                            continue
                        wait_s = min(wait_s, left)
                    self._lock.wait(wait_s)
            finally:
                self._gate.closed = True  # under the lock
        return self.stats
