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

Behaviour: every wheel state is answered by exactly one wheel command carrying the same ``stamp_s``. The
latest command is kept (u_FF is recomputed only when it changes); before any command the wheels are held
still (v_d = 0, no barrier term). Lockstep (the wheel state says so, or ``clock.mode == "lockstep"``): at a
camera-frame tick (a stamp that is a multiple of the supervisor period T_s = 0.05 s), if a ``supervisor``
token is alive, the answer waits (at most half of ``lockstep_timeout_s`` of wall time, so that it still
reaches the robot before the robot's own timeout) for a command stamped at or after that tick, so the
reference derived from that frame is the one applied; otherwise it answers at once. Real-time: it answers
at once with the latest command. Malformed messages never get here (the bus layer drops them).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass

from services.actuator.core import ActuatorCore, ActuatorOutput
from shared.bus import AliveSet, Bus, Inbox, Received
from shared.geometry import sides_to_body
from shared.keys import Topic
from shared.messages import ActuatorTelemetry, Command, Telemetry, WheelCmd, WheelState
from shared.settings import Settings

log = logging.getLogger(__name__)
STAMP_TOL_S = 1e-6
TELEMETRY_EVERY = 5


@dataclass
class ActuatorNodeStats:
    ticks: int = 0
    commands: int = 0
    lockstep_waits: int = 0
    lockstep_timeouts: int = 0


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
        self.inbox = Inbox()
        self.alive = AliveSet()
        self.stats = ActuatorNodeStats()
        self.command: Command | None = None
        self._deferred: deque[Received] = deque()
        self._pub_cmd = bus.publisher(Topic.WHEEL_CMD)
        self._pub_telemetry = bus.publisher(Topic.TELEMETRY)
        bus.subscribe_into(self.inbox, Topic.COMMAND, Topic.WHEEL_STATE)
        bus.watch_alive(self._on_alive)
        bus.declare_alive()

    def _on_alive(self, robot_id: str, service: str, alive: bool) -> None:
        self.alive.update(robot_id, service, alive)
        # Wake a lockstep wait so it notices a supervisor that went away.
        self.inbox.push(None)

    def _supervisor_alive(self) -> bool:
        return self.alive.is_alive(self.bus.robot_id, "supervisor")

    # -- message handling --------------------------------------------------------------------------

    def _apply_command(self, cmd: Command) -> None:
        self.command = cmd
        self.stats.commands += 1
        self.core.set_command(cmd.v_mps, cmd.omega_radps, cmd.E_m, cmd.O_m)

    def handle(self, item: Received | None, stop: threading.Event) -> None:
        """Apply one inbox item (a command, or a wheel state to answer)."""
        if item is None:
            return
        if isinstance(item.msg, Command):
            self._apply_command(item.msg)
        elif isinstance(item.msg, WheelState):
            self._answer(item.msg, stop)
            while self._deferred and not stop.is_set():
                deferred = self._deferred.popleft()
                if isinstance(deferred.msg, WheelState):
                    self._answer(deferred.msg, stop)

    def _needs_fresh_command(self, state: WheelState) -> bool:
        lockstep = state.lockstep or self.settings.clock.mode == "lockstep"
        if not lockstep or not is_frame_tick(state.stamp_s, self.frame_period_s):
            return False
        if self.command is not None and self.command.stamp_s >= state.stamp_s - STAMP_TOL_S:
            return False
        return self._supervisor_alive()

    def _wait_for_command(self, tick_s: float, stop: threading.Event) -> None:
        """Lockstep: take commands until one answers the frame at ``tick_s`` (or the timeout)."""
        self.stats.lockstep_waits += 1
        # Half the robot's own lockstep timeout: a late answer still reaches the robot before it gives up
        # on this tick, so a silent supervisor slows time down instead of desynchronizing it.
        deadline = time.monotonic() + 0.5 * self.settings.clock.lockstep_timeout_s
        while not stop.is_set():
            if self.command is not None and self.command.stamp_s >= tick_s - STAMP_TOL_S:
                return
            if not self._supervisor_alive():
                return
            left = deadline - time.monotonic()
            if left <= 0:
                self.stats.lockstep_timeouts += 1
                log.warning("lockstep: no command for the frame at %.2f s within the timeout", tick_s)
                return
            item = self.inbox.get(left)
            if item is None:
                continue
            if isinstance(item.msg, Command):
                self._apply_command(item.msg)
            else:
                self._deferred.append(item)

    def _answer(self, state: WheelState, stop: threading.Event) -> None:
        if self._needs_fresh_command(state):
            self._wait_for_command(state.stamp_s, stop)
        out = self.core.step(state.wheel_speed_mps)
        self._publish(state, out)

    def _publish(self, state: WheelState, out: ActuatorOutput) -> None:
        u = [float(x) for x in out.u]
        telemetry = ActuatorTelemetry(
            v_d_mps=[float(x) for x in out.v_d],
            e_mps=[float(x) for x in out.e],
            u_ff=[float(x) for x in out.u_ff],
            u_fb=[float(x) for x in out.u_fb],
            chi_hat=[float(x) for x in out.chi_hat],
            barrier_saturated=out.barrier_saturated,
        )
        self._pub_cmd.put(WheelCmd(stamp_s=state.stamp_s, u=u, telemetry=telemetry))
        if self.stats.ticks % TELEMETRY_EVERY == 0:
            speeds = state.wheel_speed_mps
            track = self.core.track_m
            v_meas, w_meas = sides_to_body(
                0.5 * (speeds[0] + speeds[2]), 0.5 * (speeds[1] + speeds[3]), track
            )
            cmd = self.command
            self._pub_telemetry.put(
                Telemetry(
                    stamp_s=state.stamp_s,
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
        """Answer wheel states until ``stop`` is set (or ``max_ticks`` have been answered)."""
        while not stop.is_set() and (max_ticks is None or self.stats.ticks < max_ticks):
            self.handle(self.inbox.get(0.2), stop)
        return self.stats
