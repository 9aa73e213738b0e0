"""A safe site with a parking heading (issue 11): reached only at rest within d_s *and* facing the heading;
an announced correction at the site (a loop closure) re-approaches without a brake."""

from __future__ import annotations

import math

import pytest

from services.supervisor.core import PoseSample, Supervisor
from shared.geometry import wrap_pi
from shared.messages import ActiveGoal, GoalSpec, MissionGoal, Mode, Point, Reason, SafeSite
from tests.supervisor.test_core import P, Sim

HEADING = 0.0


def parked_mission(heading: float | None) -> MissionGoal:
    return MissionGoal(
        stamp_s=0.0,
        mission_id="m1",
        goals=[GoalSpec(x=6.0, y=0.0)],
        safe_site=SafeSite(x=0.0, y=0.0, heading_rad=heading),
    )


class CountingSim(Sim):
    """The test robot, whose poses carry the localization's announced-correction counter."""

    corrections = 0

    def step(self, ref, pose=None, missing=frozenset()):
        pose = pose if pose is not None else PoseSample(self.x, self.y, self.th, corrections=self.corrections)
        return super().step(ref, pose, missing)


def returning(heading: float | None = HEADING) -> CountingSim:
    """Braked by a pose jump at (1.5, 0) on the way to (6, 0); now in the safe return, facing away."""
    sup = Supervisor(P)
    sim = CountingSim(sup)
    sim.step(sim.ref(0.0))
    sup.load_mission(parked_mission(heading), sim.t)
    while sim.x < 1.5:
        sim.step(sim.ref(0.2))
    sim.y += 0.3
    sim.step(sim.ref(0.2))
    while sim.sup.mode == Mode.BRAKE:
        sim.step(sim.ref(0.0))
        assert sim.t < 100
    assert sim.sup.mode == Mode.SAFE_RETURN and sim.sup.target.is_safe_site
    return sim


def drive_to_site(sim: Sim) -> None:
    """A planner-like reference to the site: turn towards it, drive, stop within 2 cm."""
    tgt = sim.sup.target
    for _ in range(4000):
        dx, dy = tgt.x_m - sim.x, tgt.y_m - sim.y
        if math.hypot(dx, dy) < 0.02:
            return
        e = wrap_pi(math.atan2(dy, dx) - sim.th)
        w = max(-0.15, min(0.15, 1.0 * e))
        sim.step(sim.ref(0.2 if abs(e) < 0.05 else 0.0, w))
    raise AssertionError("the test's reference did not reach the site")


def turn_to(sim: Sim, heading: float, until_rad: float = 0.01) -> None:
    for _ in range(4000):
        e = wrap_pi(heading - sim.th)
        if abs(e) <= until_rad:
            return
        sim.step(sim.ref(0.0, max(-0.15, min(0.15, e))))
    raise AssertionError("the test's reference did not turn")


def test_the_safe_site_target_carries_its_heading_and_tolerance() -> None:
    sim = returning()
    tgt = sim.sup.target
    assert tgt.heading_rad == HEADING and tgt.heading_tol_rad == P.heading_tol_rad
    msg = ActiveGoal(stamp_s=1.0, active=True, is_safe_site=True, heading_rad=tgt.heading_rad)
    assert msg.heading_rad == 0.0
    assert returning(None).sup.target.heading_rad is None


@pytest.mark.parametrize("off", [0.06, 0.5, -1.2, 3.0])
def test_the_safe_site_is_not_reached_before_the_heading_is(off: float) -> None:
    sim = returning()
    drive_to_site(sim)
    turn_to(sim, HEADING + off)
    # The planner claims "reached, at rest" while the heading is off: the site does not count; approach again.
    d = sim.step(sim.ref(0.0, reached=True))
    assert Reason.SAFE_SITE_REACHED not in sim.reasons, f"heading {off} rad off counted as reached"
    assert (
        d.transitions[-1].reason == Reason.SAFE_RETURN_RETRY and "parking heading" in d.transitions[-1].detail
    )
    assert sim.sup.target.active and sim.sup.target.attempt == 1 and d.mode == Mode.SAFE_RETURN
    # Turned to the heading (within the tolerance), at rest: reached.
    turn_to(sim, HEADING, until_rad=0.8 * P.heading_tol_rad)
    d = sim.step(sim.ref(0.0, reached=True))
    assert d.transitions[-1].reason == Reason.SAFE_SITE_REACHED and sim.sup.at_safe_site
    assert "rad from the parking heading" in d.transitions[-1].detail
    assert Mode.BRAKE not in sim.modes[-200:]


def test_without_a_heading_the_site_is_reached_whatever_the_heading() -> None:
    sim = returning(None)
    drive_to_site(sim)
    turn_to(sim, 2.0)
    d = sim.step(sim.ref(0.0, reached=True))
    assert d.transitions[-1].reason == Reason.SAFE_SITE_REACHED
    assert "parking heading" not in d.transitions[-1].detail


def test_a_correction_at_the_safe_site_reapproaches_without_a_brake() -> None:
    sim = returning()
    drive_to_site(sim)
    turn_to(sim, -0.6)  # half way through the parking turn
    braked, before = sim.modes.count(Mode.BRAKE), len(sim.reasons)
    # A loop closure moves the estimate 0.2 m (outside d_s) and 0.05 rad, announced in that frame.
    sim.x += 0.2
    sim.th += 0.05
    d = sim.step(
        sim.ref(0.0, 0.02),
        PoseSample(sim.x, sim.y, sim.th, corrections=1, correction_m=0.2, correction_rad=0.05),
    )
    assert d.mode == Mode.SAFE_RETURN and d.transitions[-1].reason == Reason.LOCALIZATION_CORRECTED
    sim.corrections = 1
    # The planner finishes its turn and rests: 0.2 m out, so the site is approached again (no brake).
    turn_to(sim, HEADING, until_rad=0.01)
    d = sim.step(sim.ref(0.0, reached=True))
    assert (
        d.transitions[-1].reason == Reason.SAFE_RETURN_RETRY
        and "from the safe site" in d.transitions[-1].detail
    )
    drive_to_site(sim)
    turn_to(sim, HEADING, until_rad=0.01)
    d = sim.step(sim.ref(0.0, reached=True))
    assert d.transitions[-1].reason == Reason.SAFE_SITE_REACHED
    assert sim.modes.count(Mode.BRAKE) == braked, "no brake after the correction"
    assert sim.reasons[before:] == [
        Reason.LOCALIZATION_CORRECTED,
        Reason.SAFE_RETURN_RETRY,
        Reason.SAFE_SITE_REACHED,
    ]


def test_the_parking_return_budget_has_a_second_half_turn() -> None:
    with_heading, without = returning(), returning(None)
    v_max, w_max = with_heading.sup.limits
    assert with_heading.sup._budget_s() - without.sup._budget_s() == pytest.approx(
        P.goal_time_factor * math.pi / w_max
    )


def test_missions_without_the_heading_still_validate() -> None:
    old = MissionGoal.model_validate_json(
        '{"stamp_s": 0, "mission_id": "m", "goals": [{"x": 1, "y": 2}], "safe_site": {"x": 0.5, "y": -1}}'
    )
    assert old.safe_site.heading_rad is None and old.safe_site == SafeSite(x=0.5, y=-1.0)
    plain = MissionGoal(stamp_s=0, mission_id="m", goals=[GoalSpec(x=1, y=2)], safe_site=Point(x=1, y=1))
    assert isinstance(plain.safe_site, SafeSite) and plain.safe_site.heading_rad is None
    goal = ActiveGoal.model_validate_json('{"stamp_s": 1, "active": true, "x_m": 1, "y_m": 2}')
    assert goal.heading_rad is None and goal.heading_tol_rad > 0
    with pytest.raises(ValueError):
        SafeSite(x=0, y=0, heading_rad=float("nan"))
    with pytest.raises(ValueError):
        SafeSite(x=0, y=0, heading_rad=100.0)
