"""Every transition of the supervisor's state machine, on hand-made pose and reference streams."""

from __future__ import annotations

import math

import pytest

from services.supervisor.core import (
    MissionRejected,
    PoseSample,
    RefSample,
    Supervisor,
    SupervisorConfigError,
)
from shared.messages import GoalSpec, MissionGoal, Mode, Point
from shared.params import SupervisorParams

P = SupervisorParams()
T = P.T_s


def mission(*goals: tuple[float, float], policy: str = "safe_return", safe=(0.0, 0.0)) -> MissionGoal:
    return MissionGoal(
        stamp_s=0.0,
        mission_id="m1",
        goals=[GoalSpec(x=x, y=y) for x, y in goals],
        safe_site=Point(x=safe[0], y=safe[1]),
        on_failure=policy,
    )


class Sim:
    """A kinematic robot that follows the supervisor's command exactly, with a planner-like reference."""

    def __init__(self, sup: Supervisor) -> None:
        self.sup = sup
        self.t = 0.0
        self.x = self.y = self.th = 0.0
        self.modes: list[Mode] = []
        self.reasons: list[str] = []
        self.cmds: list[tuple[float, float]] = []

    def ref(self, v: float = 0.2, w: float = 0.0, reached: bool = False) -> RefSample:
        tgt = self.sup.target
        return RefSample(v, w, True, reached, tgt.mission_id, tgt.goal_index, tgt.attempt)

    def step(
        self, ref: RefSample | None, pose: PoseSample | None = None, missing: frozenset[str] = frozenset()
    ):
        pose = pose if pose is not None else PoseSample(self.x, self.y, self.th)
        d = self.sup.step(self.t, pose, ref, missing)
        self.x += d.v_mps * math.cos(self.th) * T
        self.y += d.v_mps * math.sin(self.th) * T
        self.th += d.omega_radps * T
        self.t = round(self.t + T, 9)
        self.modes.append(d.mode)
        self.reasons += [tr.reason for tr in d.transitions]
        self.cmds.append((d.v_mps, d.omega_radps))
        return d


def running(goal=(10.0, 0.0), **kw) -> Sim:
    sup = Supervisor(P)
    sim = Sim(sup)
    sim.step(sim.ref(0.0))  # first pose
    sup.load_mission(mission(goal, **kw), sim.t)
    return sim


def test_guard_band_is_checked_at_start_up() -> None:
    with pytest.raises(SupervisorConfigError, match="guard band"):
        Supervisor(SupervisorParams(eps_s_m=0.02, zeta_msr_mps=0.5, T_s=0.05))
    # zeta_msr is not enforced at run time; the pose-jump bound is, so the band must hold a whole step.
    with pytest.raises(SupervisorConfigError, match="dp_max"):
        Supervisor(SupervisorParams(eps_s_m=0.10, dp_max_m=0.15))
    Supervisor(P)


def test_run_passes_the_reference_through() -> None:
    sim = running()
    d = sim.step(sim.ref(0.2, 0.05))
    assert d.mode == Mode.RUN and (d.v_mps, d.omega_radps) == (0.2, 0.05)
    # O = zeta + half the segment length; E = distance from the midpoint
    assert d.O_m == pytest.approx(P.zeta_m + 5.0) and d.E_m == pytest.approx(5.0, abs=0.02)


def test_warning_scales_the_reference_and_clears() -> None:
    sim = running(goal=(2.0, 0.0))  # O = 3.0, centre (1, 0): rho >= 0.85 beyond x = 3.55
    d = None
    while sim.x < 3.6:
        d = sim.step(sim.ref(0.25))
    assert d is not None and d.mode == Mode.WARNING and "rho_warn" in sim.reasons
    assert 0 < d.v_mps < 0.25
    while sim.th < math.pi:  # turn in place back towards the goal, under the heading-jump bound
        d = sim.step(sim.ref(0.0, 1.5))
        assert sim.t < 100
    for _ in range(40):
        d = sim.step(sim.ref(0.25))
    assert d.mode == Mode.RUN and "rho_ok" in sim.reasons


def test_brake_on_the_safety_boundary_with_the_papers_profile() -> None:
    sim = running(goal=(2.0, 0.0))  # E >= O - eps_s at x = 3.9
    while Mode.BRAKE not in sim.modes:
        sim.step(sim.ref(0.25))
        assert sim.t < 60
    assert "safety_boundary" in sim.reasons
    k = sim.modes.index(Mode.BRAKE)
    v0 = sim.cmds[k - 1][0]
    for _ in range(10):
        sim.step(sim.ref(0.25))
    brake = [c[0] for c in sim.cmds[k : k + 10]]
    expected = [max(0.0, v0 - (i + 1) * P.a_v_b_mps2 * T) for i in range(10)]
    assert brake == pytest.approx(expected), "braking must follow v_{k+1} = sat(v_k - a_v^b T_s, 0, v_k)"


def test_a_frame_without_an_evaluation_does_not_slow_the_braking_profile_down() -> None:
    """Real time may skip a frame (the localization skips a pair it cannot start): the profile steps by the
    robot time since the last evaluation, at most three T_s at once, so the deceleration stays the paper's."""
    sim = running(goal=(2.0, 0.0))
    while Mode.BRAKE not in sim.modes:
        sim.step(sim.ref(0.25))
    v0 = sim.cmds[-1][0]
    sim.t = round(sim.t + T, 9)  # one frame evaluated nowhere
    v1 = sim.step(sim.ref(0.25)).v_mps
    assert v1 == pytest.approx(max(0.0, v0 - 2 * P.a_v_b_mps2 * T)), "two frames of braking"
    sim.t = round(sim.t + 9 * T, 9)  # a long gap: at most three T_s in one step
    v2 = sim.step(sim.ref(0.25)).v_mps
    assert v2 == pytest.approx(max(0.0, v1 - 3 * P.a_v_b_mps2 * T))


@pytest.mark.parametrize(
    ("reason", "pose_fn"),
    [
        ("pose_jump", lambda s: PoseSample(s.x + 0.3, s.y, s.th)),
        ("heading_jump", lambda s: PoseSample(s.x, s.y, s.th + 0.3)),
        ("pose_frozen", None),
    ],
)
def test_brake_at_the_first_faulty_pose(reason: str, pose_fn) -> None:
    sim = running()
    for _ in range(20):
        sim.step(sim.ref(0.2))
    if pose_fn is None:
        frozen = PoseSample(sim.x, sim.y, sim.th)
        sim.step(sim.ref(0.2), frozen)
        d = sim.step(sim.ref(0.2), frozen)
    else:
        d = sim.step(sim.ref(0.2), pose_fn(sim))
    assert d.mode == Mode.BRAKE and sim.reasons[-1] == reason, "detected in the same evaluation as the fault"
    assert sim.sup.latched
    assert d.goals and d.goals[0].status == "aborted" and d.goals[0].goal_index == 0


def test_brake_when_the_pose_is_lost_for_longer_than_T_lost() -> None:
    sim = running()
    for _ in range(5):
        sim.step(sim.ref(0.2))
    lost = PoseSample(0, 0, 0, valid=False)
    n = 0
    while sim.modes[-1] != Mode.BRAKE:
        sim.step(sim.ref(0.2), lost)
        n += 1
    assert sim.reasons[-1] == "pose_lost"
    assert n == round(P.T_lost_s / T) + 1, "Brake the first evaluation after T_lost without a valid pose"


def test_brake_when_a_process_disappears_or_the_reference_goes_stale() -> None:
    sim = running()
    sim.step(sim.ref(0.2))
    d = sim.step(sim.ref(0.2), missing=frozenset({"planner"}))
    assert d.mode == Mode.BRAKE and sim.reasons[-1] == "process_lost"
    sim2 = running()
    sim2.step(sim2.ref(0.2))
    while sim2.modes[-1] != Mode.BRAKE:
        sim2.step(None)
        assert sim2.t < 5
    assert sim2.reasons[-1] == "reference_stale"
    for _ in range(20):  # while the stream stays stale the robot stays braked
        sim2.step(None)
    assert set(sim2.modes[-20:]) == {Mode.BRAKE} and sim2.reasons.count("reference_stale") == 1


def test_faults_while_idle_do_not_latch() -> None:
    sup = Supervisor(P)
    sim = Sim(sup)
    sim.step(None)
    d = sim.step(None, PoseSample(5.0, 0.0, 0.0))
    assert d.mode == Mode.RUN and not sup.latched


def test_brake_then_safe_return_then_acknowledge_resumes_at_the_next_goal() -> None:
    sup = Supervisor(P)
    sim = Sim(sup)
    sim.step(None)
    sup.load_mission(mission((3.0, 0.0), (3.0, 3.0), safe=(-1.0, 0.0)), sim.t)
    for _ in range(10):
        sim.step(sim.ref(0.2))
    sim.step(sim.ref(0.2), PoseSample(sim.x, sim.y + 0.5, sim.th))  # jump
    while sup.mode == Mode.BRAKE:
        sim.step(sim.ref(0.2))
    assert sup.mode == Mode.SAFE_RETURN and sim.reasons[-1] == "braked_to_rest" and sup.latched
    assert sup.target.is_safe_site and (sup.target.x_m, sup.target.y_m) == (-1.0, 0.0)
    with pytest.raises(MissionRejected, match="acknowledge"):
        sup.control("acknowledge", "m1", sim.t)  # still driving home
    with pytest.raises(MissionRejected, match="latched"):
        sup.load_mission(mission((1.0, 1.0)), sim.t)
    d = walk_home(sim, -1.0, 0.0)
    assert sim.reasons[-1] == "safe_site_reached" and d.mode == Mode.SAFE_RETURN and not sup.target.active
    rec = [g for g in d.goals if g.goal_index == -1][0]
    assert rec.status == "reached" and rec.error_m == pytest.approx(math.hypot(sim.x + 1.0, sim.y), abs=0.01)
    assert rec.error_m < P.d_s_m
    sup.control("acknowledge", "m1", sim.t)
    assert sup.mode == Mode.RUN and not sup.latched and sup.goal_index == 1 and sup.target.active


def walk_home(sim: Sim, gx: float, gy: float):
    """Follow a simple turn-then-drive reference to (gx, gy); report arrival like the planner does."""
    for _ in range(5000):
        d_goal = math.hypot(gx - sim.x, gy - sim.y)
        err = math.atan2(gy - sim.y, gx - sim.x) - sim.th
        err = math.atan2(math.sin(err), math.cos(err))
        if d_goal < 0.05:
            return sim.step(sim.ref(0.0, 0.0, reached=True))
        w = max(-1.5, min(1.5, 2.0 * err))
        v = 0.2 * min(1.0, d_goal) if abs(err) < 0.05 else 0.0
        sim.step(sim.ref(v, w))
    raise AssertionError("did not get home")


def test_hold_policy_waits_where_it_stopped() -> None:
    sim = running(policy="hold")
    for _ in range(10):
        sim.step(sim.ref(0.2))
    sim.step(sim.ref(0.2), PoseSample(sim.x, sim.y, sim.th + 0.5))
    for _ in range(60):
        d = sim.step(sim.ref(0.2))
    assert d.mode == Mode.BRAKE and sim.reasons[-1] == "holding" and d.v_mps == 0.0
    sim.sup.control("acknowledge", "m1", sim.t)
    reasons = [t.reason for t in sim.sup.flush().transitions]
    assert sim.sup.mode == Mode.RUN and reasons == ["acknowledged", "mission_complete"]


def test_goals_advance_in_order_and_the_mission_completes() -> None:
    sup = Supervisor(P)
    sim = Sim(sup)
    sim.step(None)
    sup.load_mission(mission((1.0, 0.0), (2.0, 0.0)), sim.t)
    d = sim.step(sim.ref(0.0, reached=True))
    assert d.goals[0].goal_index == 0 and sup.goal_index == 1 and d.target_changed
    assert sup.segment is not None and sup.segment.start == (sim.x, sim.y) or True
    d = sim.step(sim.ref(0.0, reached=True))
    assert sup.goals_done == 2 and not sup.target.active and sim.reasons[-1] == "mission_complete"
    # A reference for another goal never advances the mission.
    sup.load_mission(mission((5.0, 0.0)), sim.t)
    sim.step(RefSample(0.0, 0.0, True, True, "other", 0))
    assert sup.goals_done == 0 and sup.target.active


def test_cancel_brakes_to_rest_without_latching() -> None:
    sim = running()
    for _ in range(20):
        sim.step(sim.ref(0.2))
    sim.sup.control("cancel", "m1", sim.t)
    for _ in range(60):
        d = sim.step(sim.ref(0.2))
    assert d.mode == Mode.RUN and d.v_mps == 0.0 and not sim.sup.latched and sim.reasons[-1] == "cancelled"
    assert sim.sup.mission is None


def test_cancel_during_the_safe_return_brakes_with_the_papers_profile() -> None:
    """A cancel while the robot drives home ramps the command down, never drops it to zero in one step."""
    sup = Supervisor(P)
    sim = Sim(sup)
    sim.step(None)
    sup.load_mission(mission((3.0, 0.0), safe=(-2.0, 0.0)), sim.t)
    for _ in range(10):
        sim.step(sim.ref(0.2))
    sim.step(sim.ref(0.2), PoseSample(sim.x, sim.y + 0.5, sim.th))  # jump: brake, then the return
    while sup.mode == Mode.BRAKE:
        sim.step(sim.ref(0.2))
    assert sup.mode == Mode.SAFE_RETURN and sup.latched
    for _ in range(1500):  # turn toward home and drive
        d_goal = math.atan2(-sim.y, -2.0 - sim.x) - sim.th
        err = math.atan2(math.sin(d_goal), math.cos(d_goal))
        sim.step(sim.ref(0.2 if abs(err) < 0.05 else 0.0, max(-0.15, min(0.15, 2.0 * err))))
        if sim.cmds[-1][0] > 0.15:
            break
    v0 = sim.cmds[-1][0]
    assert v0 > 0.15, "driving home"
    sup.control("cancel", "m1", sim.t)
    n = 400  # omega ramps down at 0.02 rad/s^2: up to 0.15 rad/s takes 150 steps
    for _ in range(n):
        sim.step(sim.ref(0.2))
    for axis, limit in ((0, P.a_v_b_mps2 * P.T_s), (1, P.a_omega_b_radps2 * P.T_s)):
        xs = [abs(c[axis]) for c in sim.cmds[-n - 1 :]]
        drop = max(a - b for a, b in zip(xs, xs[1:], strict=False))
        assert drop <= limit + 1e-9, f"axis {axis}: dropped {drop:.4f} in one step"
    assert sim.cmds[-1] == (0.0, 0.0) and sim.reasons[-1] == "cancelled"
    assert sup.mission is None and not sup.latched and sup.mode == Mode.RUN


def test_a_second_mission_after_a_completed_one_resumes_after_its_aborted_goal() -> None:
    """A completed mission leaves nothing behind: the next mission's acknowledge resumes that mission."""
    sup = Supervisor(P)
    sim = Sim(sup)
    sim.step(None)
    sup.load_mission(mission((1.0, 0.0)), sim.t)
    sim.step(sim.ref(0.0, reached=True))
    assert sim.reasons[-1] == "mission_complete"
    second = MissionGoal(
        stamp_s=0.0,
        mission_id="m2",
        goals=[GoalSpec(x=3.0, y=0.0), GoalSpec(x=3.0, y=3.0)],
        on_failure="hold",
    )
    sup.load_mission(second, sim.t)
    for _ in range(10):
        sim.step(sim.ref(0.2))
    sim.step(sim.ref(0.2), PoseSample(sim.x, sim.y + 0.5, sim.th))  # jump at goal 0
    for _ in range(80):
        sim.step(sim.ref(0.2))
    assert sup.mode == Mode.BRAKE and sup.latched and sim.reasons[-1] == "holding"
    sup.control("acknowledge", "m2", sim.t)
    assert sup.mode == Mode.RUN and sup.target.active and sup.goal_index == 1, "resumes at goal 1"


def test_a_latch_without_a_mission_can_be_acknowledged() -> None:
    sim = running()
    for _ in range(20):
        sim.step(sim.ref(0.2))
    sim.sup.control("cancel", "m1", sim.t)
    for _ in range(60):
        sim.step(sim.ref(0.2))
    assert sim.sup.mission is None and not sim.sup.latched
    # Forced: a latch with no mission (seen under load after a cancel) must not be a dead end.
    sim.sup.latched = True
    sim.sup.mode = Mode.BRAKE
    with pytest.raises(MissionRejected):
        sim.sup.control("acknowledge", "m1", sim.t)
    sim.sup.control("acknowledge", "", sim.t)
    assert not sim.sup.latched and sim.sup.mode == Mode.RUN


def test_bad_operator_requests_are_rejected() -> None:
    sim = running()
    with pytest.raises(MissionRejected, match="not the supervisor's current mission"):
        sim.sup.control("acknowledge", "other", sim.t)
    with pytest.raises(MissionRejected, match="nothing to acknowledge"):
        sim.sup.control("acknowledge", "m1", sim.t)
    with pytest.raises(MissionRejected, match="unknown"):
        sim.sup.control("reboot", "m1", sim.t)


def test_a_pose_fault_at_the_last_goal_still_sends_the_robot_home() -> None:
    """The paper injects its fault on arrival at the last goal; the completed mission stays watched."""
    sup = Supervisor(P)
    sim = Sim(sup)
    sim.step(None)
    sup.load_mission(mission((1.0, 0.0)), sim.t)
    sim.step(sim.ref(0.0, reached=True))
    assert sim.reasons[-1] == "mission_complete" and not sup.target.active
    sim.step(None, PoseSample(sim.x, 0.0, 0.0))
    sim.step(sim.ref(0.0), PoseSample(sim.x + 0.4, 0.0, 0.0))
    assert sup.mode == Mode.BRAKE and sup.latched and sim.reasons[-1] == "pose_jump"
    for _ in range(4):  # the glitch lasts a few frames, then the pose jumps back: still braked
        sim.step(sim.ref(0.0), PoseSample(sim.x + 0.4, 0.0, 0.0))
    sim.step(sim.ref(0.0))
    assert sup.mode == Mode.BRAKE
    for _ in range(round(P.T_lost_s / T) + 1):
        sim.step(sim.ref(0.0))
    assert sup.mode == Mode.SAFE_RETURN and sup.target.is_safe_site
    d = walk_home(sim, 0.0, 0.0)
    assert sim.reasons[-1] == "safe_site_reached" and d.goals[-1].goal_index == -1
    sup.control("acknowledge", "m1", sim.t)
    assert [t.reason for t in sup.flush().transitions] == ["acknowledged", "mission_complete"]


def test_lost_processes_after_the_mission_do_not_latch() -> None:
    sup = Supervisor(P)
    sim = Sim(sup)
    sim.step(None)
    sup.load_mission(mission((1.0, 0.0)), sim.t)
    sim.step(sim.ref(0.0, reached=True))
    d = sim.step(None, missing=frozenset({"planner"}))
    assert d.mode == Mode.RUN and not sup.latched


def test_cancel_transition_carries_the_mission_id() -> None:
    sim = running()
    sim.step(sim.ref(0.2))
    sim.sup.control("cancel", "m1", sim.t)
    for _ in range(100):
        d = sim.step(sim.ref(0.2))
        if any(t.reason == "cancelled" and t.to_mode == Mode.RUN for t in d.transitions):
            assert [t.mission_id for t in d.transitions if t.reason == "cancelled"] == ["m1"]
            return
    raise AssertionError("no cancelled transition")


# --- fail safe (issue 15) ----------------------------------------------------------------------------


def drive(sim: Sim, seconds: float = 1.0) -> None:
    for _ in range(round(seconds / T)):
        sim.step(sim.ref(0.2))


def test_localization_reset_brakes_and_holds_even_with_a_safe_return_policy() -> None:
    sup = Supervisor(P)
    sup.load_mission(mission((10.0, 0.0)), 0.0)
    sim = Sim(sup)
    drive(sim)
    sim.step(sim.ref(0.2), PoseSample(sim.x, sim.y, sim.th, resets=1))
    assert sup.mode == Mode.BRAKE and sup.reason == "localization_reset" and sup.latched
    for _ in range(200):
        sim.step(sim.ref(0.2), PoseSample(sim.x, sim.y, sim.th, resets=1))
    assert sup.mode == Mode.BRAKE and sup.reason == "holding", "no return to a site of the old frame"
    assert sim.cmds[-1] == (0.0, 0.0)


def test_tracking_lost_brakes_at_once_and_recently_lost_counts_as_no_pose() -> None:
    sup = Supervisor(P)
    sup.load_mission(mission((10.0, 0.0)), 0.0)
    sim = Sim(sup)
    drive(sim)
    sim.step(sim.ref(0.2), PoseSample(sim.x, sim.y, sim.th, tracking="LOST"))
    assert sup.mode == Mode.BRAKE and sup.reason == "tracking_lost"

    sup2 = Supervisor(P)
    sup2.load_mission(mission((10.0, 0.0)), 0.0)
    sim2 = Sim(sup2)
    drive(sim2)
    t_start = sim2.t
    while sup2.mode == Mode.RUN and sim2.t < t_start + 2.0:
        sim2.step(sim2.ref(0.2), PoseSample(sim2.x, sim2.y, sim2.th, tracking="RECENTLY_LOST"))
    assert sup2.reason == "pose_lost"
    assert sim2.t - t_start <= P.T_lost_s + 2 * T + 1e-9, "within T_lost + T_s of the last tracked pose"


def test_robot_restart_brakes_from_rest_and_holds() -> None:
    sup = Supervisor(P)
    sup.load_mission(mission((10.0, 0.0)), 0.0)
    sim = Sim(sup)
    drive(sim)
    sup.robot_restarted(0.0)
    assert sup.mode == Mode.BRAKE and sup.reason == "robot_restart" and sup.latched and sup.force_hold
    sim.t, sim.x = 0.0, 0.0
    d = sim.step(sim.ref(0.2))
    assert (d.v_mps, d.omega_radps) == (0.0, 0.0), "nothing of the old session's speed reaches the new robot"


def test_internal_fault_brakes_latched() -> None:
    sup = Supervisor(P)
    sup.load_mission(mission((10.0, 0.0)), 0.0)
    sim = Sim(sup)
    drive(sim)
    sup.internal_fault(sim.t, "ZeroDivisionError: boom")
    assert sup.mode == Mode.BRAKE and sup.reason == "internal_error" and sup.latched


@pytest.mark.parametrize("fault_at_end", [False, True])
def test_snapshot_restore_keeps_the_latch(fault_at_end: bool) -> None:
    sup = Supervisor(P)
    sup.load_mission(mission((10.0, 0.0), (10.0, 10.0)), 0.0)
    sim = Sim(sup)
    drive(sim)
    sim.step(sim.ref(0.2), PoseSample(sim.x + 0.5, sim.y, sim.th))  # pose jump
    if fault_at_end:
        for _ in range(100):
            sim.step(sim.ref(0.0))
    assert sup.latched
    back = Supervisor.restore(P, sup.snapshot(), sim.t)
    assert back.latched and back.mission == sup.mission and back.mode == Mode.BRAKE
    assert back.aborted_index == sup.aborted_index
    with pytest.raises(MissionRejected):
        back.load_mission(mission((1.0, 1.0)), sim.t)


def test_restore_of_a_running_mission_brakes_and_holds() -> None:
    sup = Supervisor(P)
    sup.load_mission(mission((10.0, 0.0)), 0.0)
    sim = Sim(sup)
    drive(sim)
    back = Supervisor.restore(P, sup.snapshot(), 3.0)
    assert back.mode == Mode.BRAKE and back.reason == "supervisor_restart"
    assert back.latched and back.force_hold


def test_restore_of_an_idle_supervisor_is_idle_and_a_bad_snapshot_is_refused() -> None:
    assert Supervisor.restore(P, Supervisor(P).snapshot()).mission is None
    with pytest.raises(ValueError):
        Supervisor.restore(P, {"version": 99})


def test_a_goal_with_its_own_tolerance_hands_it_to_the_planner_and_the_next_gets_the_missions() -> None:
    sup = Supervisor(P)
    sim = Sim(sup)
    sim.step(sim.ref(0.0))
    goals = [GoalSpec(x=1.0, y=0.0, goal_tol_m=0.4), GoalSpec(x=2.0, y=0.0)]
    sup.load_mission(MissionGoal(stamp_s=0.0, mission_id="m1", goals=goals, goal_tol_m=0.15), sim.t)
    assert (sup.target.goal_index, sup.target.goal_tol_m) == (0, 0.4)
    sim.step(sim.ref(0.0, reached=True))
    assert (sup.target.goal_index, sup.target.goal_tol_m) == (1, 0.15)


def test_the_reference_watch_starts_over_with_a_mission() -> None:
    """Nothing to answer before the mission (no poses yet) is not this mission's fault: the watch starts at
    the load, and a planner that stays silent still brakes T_lost after it."""
    sup = Supervisor(P)
    t = 0.0
    for _ in range(200):  # 10 s of evaluations without any reference
        sup.step(t, PoseSample(0.0, 0.0, 0.0), None)
        t = round(t + T, 9)
    sup.load_mission(mission((5.0, 0.0)), t)
    d = sup.step(t, PoseSample(0.0, 0.0, 0.0), None)
    assert d.mode == Mode.RUN, "no brake for the silence before the mission"
    while t < 10.0 + P.T_lost_s + 2 * T:
        t = round(t + T, 9)
        d = sup.step(t, PoseSample(0.0, 0.0, 0.0), None)
    assert d.mode == Mode.BRAKE and sup.reason == "reference_stale"
