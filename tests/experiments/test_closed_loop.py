"""The whole stack as separate processes over a real router, in lockstep: goals, a fault, the safe return."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from services.experiments.sequences import parse_goals
from services.launcher import module_exists
from shared.params import load_params

pytestmark = pytest.mark.integration
needs_stack = pytest.mark.skipif(
    not (module_exists("services.planner.__main__") and module_exists("services.actuator.__main__")),
    reason="needs the planner and actuator services",
)
SUP = load_params("paper").supervisor


def experiment(tmp_path, *args: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "services.cli", "experiment", "run", "--out", str(tmp_path), *args, "--json"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@needs_stack
def test_fault_free_mission_reaches_every_goal_without_braking(tmp_path) -> None:
    r = experiment(tmp_path, "--terrain", "asphalt", "--goals", "2,0;2,2", "--seed", "3", "--timing")
    assert [g["status"] for g in r["goals"]] == ["reached", "reached"], r["modes"]
    # Where the wall time went, from the services' timing records.
    frame, tick = r["timing"]["frame_tick"], r["timing"]["ordinary_tick"]
    assert frame["samples"] > 100 and tick["samples"] > 400
    assert frame["steps"][-1]["event"] == "robot rcv wheel_cmd" and len(frame["steps"]) == 9
    assert all(s["step_ms"] > 0 for s in frame["steps"] + tick["steps"]), "causal order across processes"
    assert frame["total_ms"] > tick["total_ms"], "a frame tick waits for the whole chain"
    assert r["timing"]["robot_turnaround_ms"] > 0 and r["timing"]["tick_wall_ms_mean"] > 0
    assert r["brakes"] == 0 and r["fault"] is None
    assert all(g["error_m"] <= 0.10 for g in r["goals"])
    assert r["rmse_m"] is not None and r["robot_s"] > 0 and r["wall_s"] > 0
    assert (tmp_path / "trajectory.png").exists() and (tmp_path / "tracking.png").exists()


@needs_stack
def test_vision_in_the_loop_reaches_a_goal_from_rendered_frames(tmp_path) -> None:
    # Every service a process, lockstep, the pose from the camera's rendered stereo pairs (not the stand-in).
    r = experiment(
        tmp_path, "--terrain", "asphalt", "--goals", "1.5,0", "--localization", "stereo", "--seed", "0"
    )
    assert r["localization"] == "stereo"
    assert [g["status"] for g in r["goals"]] == ["reached"], r["modes"]
    assert r["brakes"] == 0 and r["fault"] is None
    assert r["goals"][0]["error_m"] <= 0.10 and r["rmse_truth_m"] is not None and r["rmse_truth_m"] <= 0.10


@needs_stack
def test_pose_fault_is_detected_at_once_and_the_robot_returns_to_the_safe_site(tmp_path) -> None:
    r = experiment(
        tmp_path,
        "--terrain",
        "soft",
        "--goals",
        "2,0;2,2;0,2",
        "--fault",
        "pose_jump",
        "--fault-goal",
        "2",
        "--seed",
        "5",
    )
    f = r["fault"]
    assert [g["status"] for g in r["goals"]][:2] == ["reached", "reached"]
    assert f["injected_at_s"] is not None and f["detected_at_s"] is not None
    assert f["detection_delay_s"] <= SUP.T_s + 1e-6, "detected within one supervisor period"
    assert f["detected_reason"] == "pose_jump"
    sequence = [m["to"] for m in f["modes"]]
    assert "BRAKE" in sequence and sequence[sequence.index("BRAKE") + 1] == "SAFE_RETURN"
    assert r["safe_return"] is not None and r["safe_return"]["error_m"] <= SUP.d_s_m


@needs_stack
def test_same_seed_gives_the_same_run(tmp_path) -> None:
    # A short goal with a turn in it: two runs of it are enough to see any nondeterminism in the loop.
    a = experiment(tmp_path / "a", "--terrain", "asphalt", "--goals", "1,0.5", "--seed", "9")
    b = experiment(tmp_path / "b", "--terrain", "asphalt", "--goals", "1,0.5", "--seed", "9")
    assert a["goals"] == b["goals"] and a["robot_s"] == b["robot_s"]


def test_bad_goal_lists_are_rejected_clearly() -> None:
    for text, message in (("", "no goals"), ("1,2;3", "must be 'x,y'"), ("a,b", "non-numeric")):
        with pytest.raises(ValueError, match=message):
            parse_goals(text)
    out = subprocess.run(
        [sys.executable, "-m", "services.cli", "experiment", "run", "--goals", "1,1", "--fault", "pose_jump"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode != 0 and "--fault-goal" in out.stderr


@needs_stack
def test_an_announced_correction_replans_over_the_bus_without_a_brake(tmp_path) -> None:
    """The localization moves the pose 0.4 m for good (four times dp_max) and announces it in the same Pose:
    the supervisor logs ``localization_corrected``, re-plans from the corrected pose and never brakes."""
    r = experiment(
        tmp_path,
        "--terrain",
        "asphalt",
        "--goals",
        "1,0;1,1",  # two 1 m legs: the correction on arrival at the first, the second reached after it
        "--fault",
        "pose_correction",
        "--fault-goal",
        "1",
        "--fault-magnitude",
        "0.4",
        "--fault-duration",
        "0",
        "--seed",
        "4",
    )
    reasons = [m["reason"] for m in r["modes"]]
    assert "localization_corrected" in reasons, reasons
    assert r["brakes"] == 0 and "BRAKE" not in [m["to"] for m in r["modes"]]
    assert [g["status"] for g in r["goals"]] == ["reached", "reached"]


@needs_stack
@pytest.mark.parametrize("terrain", ["asphalt", "soft"])
def test_the_papers_planner_runs_the_closed_loop_and_every_goal_ends(tmp_path, terrain: str) -> None:
    """The paper's own planner in the loop (issue 12): named in the result, every goal ends (reached) and
    nothing waits silently: no goal runs out of its budget on a fault-free run."""
    r = experiment(tmp_path, "--terrain", terrain, "--goals", "2,0;2,2", "--planner", "paper", "--seed", "2")
    assert r["planner"] == "paper"
    assert [g["status"] for g in r["goals"]] == ["reached", "reached"], r["modes"]
    # "Reached" is d <= goalTol; the paper's plain brake to rest may then carry the robot a little past it.
    assert all(g["error_m"] <= 0.25 for g in r["goals"]), r["goals"]
    assert r["brakes"] == 0 and "goal_timeout" not in [m["reason"] for m in r["modes"]]
