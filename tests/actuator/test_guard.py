"""The actuator's command guard: fresh commands pass unchanged, stale ones end in the bounded brake."""

from __future__ import annotations

import pytest

from services.actuator.guard import CommandGuard, GuardedCommand, GuardStatus
from shared.messages import Mode
from shared.params import SupervisorParams

P = SupervisorParams()
DT = 0.01  # wheel-state period


def cmd(t: float, v: float, w: float = 0.0, mode: Mode = Mode.RUN) -> GuardedCommand:
    return GuardedCommand(t, v, w, 1.0, 5.0, mode)


def test_fresh_commands_pass_unchanged() -> None:
    g = CommandGuard(P)
    assert g.at(0.0).status == GuardStatus.IDLE, "nothing commanded yet: hold still"
    g.offer(cmd(0.0, 0.2, 0.05))
    for k in range(5):
        a = g.at(k * DT)
        assert (a.v_mps, a.omega_radps, a.status) == (0.2, 0.05, GuardStatus.FRESH)


def test_stale_command_brakes_with_the_bounded_deceleration_and_never_replays() -> None:
    g = CommandGuard(P)
    g.offer(cmd(0.0, 0.25, 0.04))
    speeds = []
    t = 0.0
    while t < 5.0:
        a = g.at(t)
        speeds.append((t, a.v_mps, a.omega_radps, a.status))
        t = round(t + DT, 6)
    fresh = [s for s in speeds if s[3] == GuardStatus.FRESH]
    assert fresh[-1][0] == pytest.approx(g.timeout_s, abs=1e-9), "fresh for exactly the timeout"
    stale = [s for s in speeds if s[3] == GuardStatus.STALE]
    assert stale, "then the actuator's own brake"
    for (t0, v0, w0, _), (t1, v1, w1, _) in zip(stale, stale[1:], strict=False):
        assert v1 <= v0 + 1e-12 and w1 <= w0 + 1e-12, "never speeds up"
        assert v0 - v1 <= P.a_v_b_mps2 * (t1 - t0) + 1e-9, f"deceleration bounded at {t1}"
        assert w0 - w1 <= P.a_omega_b_radps2 * (t1 - t0) + 1e-9
    assert stale[-1][1] == 0.0 and stale[-1][2] == 0.0, "comes to rest"
    # Stopping time: from 0.25 m/s at 0.1 m/s^2 (one T_s of slack) after the timeout.
    stopped = next(s[0] for s in stale if s[1] == 0.0)
    assert stopped == pytest.approx(g.timeout_s + 0.25 / P.a_v_b_mps2 - P.T_s, abs=2 * DT)


def test_supervisor_brake_staircase_passes_unchanged() -> None:
    """The supervisor's own profile (one step of a_v^b T_s per evaluation) is exactly what is applied."""
    g = CommandGuard(P)
    g.offer(cmd(0.0, 0.2))
    g.at(0.0)
    v = 0.2
    t = 0.0
    for _frame in range(60):
        t = round(t + P.T_s, 6)
        v = max(0.0, v - P.a_v_b_mps2 * P.T_s)
        g.offer(cmd(t, v, 0.0, Mode.BRAKE))
        for k in range(5):
            a = g.at(round(t + k * DT, 6))
            assert a.v_mps == v, f"at {t + k * DT}: applied {a.v_mps} != commanded {v}"


def test_brake_at_zero_from_a_restarted_supervisor_is_ramped_not_stepped() -> None:
    g = CommandGuard(P)
    g.offer(cmd(0.0, 0.25))
    g.at(0.0)
    g.offer(cmd(0.05, 0.0, 0.0, Mode.BRAKE))  # a fresh supervisor that does not know the speed
    a = g.at(0.05)
    assert a.status == GuardStatus.BRAKE
    assert a.v_mps == pytest.approx(0.25 - P.a_v_b_mps2 * P.T_s), "one supervisor step, not a stop"


def test_restarted_actuator_does_not_drive_a_stopped_robot_with_a_ramping_brake() -> None:
    g = CommandGuard(P)  # nothing applied yet
    g.offer(cmd(3.0, 0.18, 0.01, Mode.BRAKE))
    a = g.at(3.0)
    assert (a.v_mps, a.omega_radps) == (0.0, 0.0)


def test_far_future_and_out_of_order_commands_are_refused() -> None:
    g = CommandGuard(P)
    g.offer(cmd(0.0, 0.1))
    g.at(0.0)
    assert not g.offer(cmd(1.0e6, 1.0)), "a far-future stamp would outrank every genuine command"
    assert g.offer(cmd(0.05, 0.12))
    assert not g.offer(cmd(0.04, 0.3)), "older than the command held"
    assert g.at(0.05).v_mps == 0.12
    # A far-future command taken before any wheel state told the time is dropped at the first state.
    h = CommandGuard(P)
    h.offer(cmd(1.0e6, 1.0))
    assert h.at(0.0).status == GuardStatus.IDLE and h.rejected_future == 1


def test_reset_forgets_the_command() -> None:
    g = CommandGuard(P)
    g.offer(cmd(100.0, 0.2))
    g.at(100.0)
    g.reset()
    assert g.at(0.0).status == GuardStatus.IDLE


@pytest.mark.parametrize("periods", [3, 5])
def test_the_freshness_bound_is_the_profile_parameter(periods: int) -> None:
    """``command_fresh_periods`` sizes the bound (links that add delay need more), nothing else does."""
    g = CommandGuard(SupervisorParams(command_fresh_periods=periods))
    assert g.timeout_s == pytest.approx(periods * P.T_s)
    g.offer(cmd(0.0, 0.2))
    assert g.at(periods * P.T_s - DT).status == GuardStatus.FRESH
    assert g.at(periods * P.T_s + DT).status == GuardStatus.STALE, "one wheel state past it: braking"


def test_a_brake_command_above_what_is_applied_does_not_hold_it() -> None:
    """After its own brake (the supervisor cut off), a Brake staircase that restarts from the supervisor's
    last command is above what is applied: the ramp goes on down at the bound instead of holding there
    (found in the four-host partition: omega held at 0.018 rad/s for 11 s after the heal)."""
    g = CommandGuard(P)
    g.offer(cmd(0.0, 0.2, 0.12))
    t = 0.0
    while t < 1.0:  # stale from 0.15 s: the actuator's own brake
        a = g.at(t)
        t = round(t + DT, 6)
    assert a.status == GuardStatus.STALE and 0.0 < a.omega_radps < 0.12
    applied = (a.v_mps, a.omega_radps)
    v_cmd, w_cmd = 0.19, 0.117  # the supervisor's staircase from what it last sent
    while t < 8.0:
        if abs(t / P.T_s - round(t / P.T_s)) < 1e-6:
            v_cmd = max(0.0, v_cmd - P.a_v_b_mps2 * P.T_s)
            w_cmd = max(0.0, w_cmd - P.a_omega_b_radps2 * P.T_s)
            g.offer(cmd(t, v_cmd, w_cmd, Mode.BRAKE))
        a = g.at(t)
        assert a.status == GuardStatus.BRAKE
        assert a.v_mps <= applied[0] + 1e-12 and a.omega_radps <= applied[1] + 1e-12, "never speeds up"
        if applied[1] > 0.0 and w_cmd > applied[1]:
            assert a.omega_radps < applied[1], f"at {t}: held at {applied[1]} under a higher Brake command"
        applied = (a.v_mps, a.omega_radps)
        t = round(t + DT, 6)
    # From 0.12 rad/s at 0.15 s, the bound brings omega to zero by 0.15 + 0.12 / 0.02 = 6.15 s (+ slack).
    assert applied == (0.0, 0.0)
