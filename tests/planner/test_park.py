"""The parking turn at the safe site (issue 11): at the goal, v = 0, turn in place to the goal's heading."""

from __future__ import annotations

import math

import pytest

from services.planner.kinematics import PARK_OMEGA_MIN_RADPS, park_turn_step
from services.planner.policy import DEFAULT_PLANNER_PROFILE, Goal, PlannerCore, load_policy
from shared.geometry import wrap_pi
from shared.params import load_params

P = load_params("paper").planner


@pytest.fixture(scope="module", params=["paper", DEFAULT_PLANNER_PROFILE])
def core(request) -> PlannerCore:
    return PlannerCore(load_policy(load_params(request.param)))


def turn(core: PlannerCore, theta0: float, heading: float | None, ratio: float = 1.0, steps: int = 6000):
    """Hold the robot on the goal and turn it by ``ratio`` x the reference (a slipping robot: < 1)."""
    core.set_goal(None)  # the fixture's core is shared: start every turn afresh
    core.set_goal(Goal("m", -1, 0.02, 0.0, 0.10, is_safe_site=True, heading_rad=heading))
    th, outs = theta0, []
    for _ in range(steps):
        out = core.step(0.0, 0.0, th)
        outs.append(out)
        th = wrap_pi(th + ratio * out.omega_radps * P.dt_s)
        if out.rest_event:
            break
    return outs, th


@pytest.mark.parametrize("ratio", [1.0, 0.55, 0.15])
@pytest.mark.parametrize(
    ("theta0", "heading"), [(-1.28, 0.0), (2.9, -2.9), (0.3, 0.0), (0.0, 3.1), (0.04, 0.0)]
)
def test_the_parking_turn_reaches_the_heading_within_the_limits(core, theta0, heading, ratio) -> None:
    outs, th = turn(core, theta0, heading, ratio)
    tol = 0.05
    assert outs[-1].rest_event and outs[-1].goal_reached, f"{theta0} -> {heading} at {ratio}: not parked"
    assert abs(wrap_pi(th - heading)) <= tol, f"{theta0} -> {heading} at {ratio}: ends {th:.4f}"
    assert sum(o.rest_event for o in outs) == 1
    assert all(o.v_mps == 0.0 for o in outs), "a turn in place"
    assert not any(o.goal_reached for o in outs[:-1]), "not reached before the heading is"
    w = [0.0] + [o.omega_radps for o in outs]
    steps = [abs(b - a) for a, b in zip(w, w[1:], strict=False)]
    assert max(steps) <= P.a_omega_max_radps2 * P.dt_s + 1e-12, "rate limit"
    assert max(abs(x) for x in w) <= P.omega_max_radps + 1e-12
    short = abs(wrap_pi(theta0 - heading)) <= tol
    if not short:
        # While turning (the reference away from zero), never slower than the drives realize once ramped up.
        peak = max(range(len(w)), key=lambda i: abs(w[i]))
        assert abs(w[peak]) >= PARK_OMEGA_MIN_RADPS - 1e-12
        assert all(x * wrap_pi(heading - theta0) >= -1e-12 for x in w[: peak + 1]), "turns the short way"


def test_no_heading_no_turn(core) -> None:
    outs, th = turn(core, 1.0, None)
    assert outs[0].rest_event and outs[0].goal_reached and th == 1.0
    assert all(o.omega_radps == 0.0 for o in outs)


def test_the_parking_turn_brakes_when_the_supervisor_does(core) -> None:
    core.set_goal(None)
    core.set_goal(Goal("m", -1, 0.0, 0.0, 0.10, is_safe_site=True, heading_rad=1.0))
    for _ in range(100):
        out = core.step(0.0, 0.0, 0.0)
    assert out.omega_radps > 0.05
    w = out.omega_radps
    held = core.step(0.0, 0.0, 0.0, hold=True)
    assert held.omega_radps == pytest.approx(w - P.a_omega_max_radps2 * P.dt_s)
    assert not held.goal_reached


def test_park_turn_step_ends_exactly_at_zero() -> None:
    w = 0.0
    for _ in range(400):
        w = park_turn_step(w, 0.5, 0.05, P)
    assert w == pytest.approx(math.sqrt(2 * P.a_omega_max_radps2 * 0.5), abs=1e-3) or w == P.omega_max_radps
    for _ in range(400):
        w = park_turn_step(w, 0.01, 0.05, P)
    assert w == 0.0
