"""What the actuator applies: the supervisor's command while it is fresh, its own bounded brake otherwise.

Pure: no bus, no clock; robot time comes in with every wheel state. This is the actuator's layer of the
fail-safe (README "Fail safe"): if the supervisor dies, hangs or is cut off, the actuator must not hold
its last command forever. Rules, evaluated at every wheel state (robot time ``t``):

| situation | applied body command |
|---|---|
| no command ever (or since a robot restart) | hold still: v = omega = 0, no barrier |
| the latest command is older than ``timeout_s`` (stale) | bounded deceleration to 0 from what was applied |
| a fresh command in Run, Warning or Safe-return | the command as it is |
| a fresh command in Brake | the command, never faster than before, never slowing beyond the bound (*) |
| the robot's watchdog tripped (the node's rule) | forget what was applied: hold still until a new command |

(*) A Brake command above what is applied does not hold the applied value: the bounded deceleration goes on.

The bounded deceleration is the supervisor's own profile (a_v^b, a_omega^b of table 11) in continuous robot
time, with one T_s of slack so that the supervisor's staircase (one step of a T_s per evaluation) passes
unchanged. So a fault-free run applies exactly what the supervisor commands, a restarted supervisor whose
first command is a Brake at zero speed cannot stop the 6000 kg robot harder than the profile, and a restarted
actuator (nothing applied yet) cannot drive a robot the watchdog had stopped with a Brake command that is
still ramping down.

When the robot's watchdog has stopped the drives (no applied wheel command for 0.2 s of robot time: the
wheel-state stream was cut, say by a router restart, or this process stalled), what the guard last applied
is no longer the robot's motion, and a bounded brake from it would drive the stopped robot back up: the node
calls :meth:`CommandGuard.reset` on such a wheel state (found by the four-host router-restart measurement,
README "Across hosts, measured").

When the supervisor's liveliness token leaves (a killed process is noticed as soon as its link closes) the
node calls :meth:`CommandGuard.expire`: the brake starts at the next wheel state instead of after the timeout.

A command stamped more than ``ahead_s`` after the latest wheel state is refused (a far-future stamp would
otherwise outrank every genuine command), and a command older than ``timeout_s`` is never replayed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from shared.messages import Mode
from shared.params import SupervisorParams

SLACK_TOL = 1e-9


class GuardStatus(StrEnum):
    IDLE = "idle"  # no command yet: hold still
    FRESH = "fresh"  # the supervisor's command as it is
    BRAKE = "brake"  # the supervisor's Brake, bounded
    STALE = "stale"  # the actuator's own brake: no fresh command


@dataclass(frozen=True)
class GuardedCommand:
    stamp_s: float
    v_mps: float
    omega_radps: float
    E_m: float
    O_m: float
    mode: Mode


@dataclass(frozen=True)
class Applied:
    v_mps: float
    omega_radps: float
    E_m: float | None
    O_m: float | None
    status: GuardStatus


def _toward_zero(prev: float, target: float, floor: float) -> float:
    """Magnitude-limited step: keep ``prev``'s sign, never above |prev|, never below the brake floor.

    A Brake target above what is applied (the actuator had been braking on its own, e.g. while the
    supervisor was cut off, and the supervisor's staircase starts again from the command it last sent) is
    not held at |prev|: the ramp goes on down the floor, so a robot that was braking keeps braking.
    """
    if prev == 0.0:
        return 0.0
    same_sign = target != 0.0 and math.copysign(1.0, target) == math.copysign(1.0, prev)
    aim = abs(target) if same_sign else 0.0
    if aim > abs(prev):
        aim = 0.0
    return math.copysign(min(abs(prev), max(aim, floor)), prev)


class CommandGuard:
    """Holds the latest supervisor command and decides what is applied at each wheel state."""

    def __init__(
        self, params: SupervisorParams, timeout_s: float | None = None, ahead_s: float | None = None
    ) -> None:
        self.T_s = params.T_s
        self.a_v = params.a_v_b_mps2
        self.a_w = params.a_omega_b_radps2
        self.timeout_s = params.command_fresh_periods * params.T_s if timeout_s is None else timeout_s
        self.ahead_s = params.T_s if ahead_s is None else ahead_s
        self.rejected_future = 0
        self.rejected_old = 0
        self.stale_ticks = 0
        self.reset()

    def reset(self) -> None:
        """Forget everything (a robot restart): hold still until a fresh command arrives."""
        self.command: GuardedCommand | None = None
        self.state_s: float | None = None
        self.applied: tuple[float, float] | None = None
        self._barrier: tuple[float, float] | None = None
        self._brake_from: tuple[float, float, float] | None = None  # t0, |v0|, |w0|
        self._expired = False

    def expire(self) -> None:
        """The command's source is gone (the supervisor's liveliness token left): stale from now on,
        without waiting for the timeout."""
        self._expired = True

    def offer(self, cmd: GuardedCommand) -> bool:
        """A command from the supervisor; False when it is refused (far future, older than the one held)."""
        if self.state_s is not None and cmd.stamp_s > self.state_s + self.ahead_s:
            self.rejected_future += 1
            return False
        if self.command is not None and cmd.stamp_s < self.command.stamp_s:
            self.rejected_old += 1  # out of order: the newer one stands
            return False
        self.command = cmd
        self._expired = False
        return True

    def at(self, t_s: float) -> Applied:
        """What to apply at the wheel state of robot time ``t_s``."""
        self.state_s = t_s
        cmd = self.command
        if cmd is not None and cmd.stamp_s > t_s + self.ahead_s:
            # Taken before any wheel state told the time, and from the future after all.
            self.rejected_future += 1
            self.command = cmd = None
        if cmd is None and self.applied is None:
            return Applied(0.0, 0.0, None, None, GuardStatus.IDLE)
        fresh = cmd is not None and not self._expired and t_s - cmd.stamp_s <= self.timeout_s + SLACK_TOL
        if fresh and cmd is not None and cmd.mode != Mode.BRAKE:
            self._brake_from = None
            self.applied = (cmd.v_mps, cmd.omega_radps)
            self._barrier = (cmd.E_m, cmd.O_m)
            return Applied(cmd.v_mps, cmd.omega_radps, cmd.E_m, cmd.O_m, GuardStatus.FRESH)
        prev = self.applied if self.applied is not None else (0.0, 0.0)
        if self._brake_from is None:
            self._brake_from = (t_s, abs(prev[0]), abs(prev[1]))
        t0, v0, w0 = self._brake_from
        elapsed = max(0.0, t_s - t0) + self.T_s
        floor_v = max(0.0, v0 - self.a_v * elapsed) - SLACK_TOL
        floor_w = max(0.0, w0 - self.a_w * elapsed) - SLACK_TOL
        if fresh and cmd is not None:
            target = (cmd.v_mps, cmd.omega_radps)
            self._barrier = (cmd.E_m, cmd.O_m)
            status = GuardStatus.BRAKE
        else:
            target = (0.0, 0.0)
            self.stale_ticks += 1
            status = GuardStatus.STALE
        v = _toward_zero(prev[0], target[0], floor_v)
        w = _toward_zero(prev[1], target[1], floor_w)
        self.applied = (v, w)
        E, O = self._barrier if self._barrier is not None else (None, None)
        return Applied(v, w, E, O, status)
