"""Physics sanity of the simulated robot over many commands and both terrains."""

from __future__ import annotations

import numpy as np
import pytest

from services.robot.core import BatchRobot, RobotError, SimRobot
from services.robot.model import GRAVITY_MPS2, TERRAIN_PARAMS, RobotParams, wheel_drives
from services.robot.response import step_response

COMMANDS = np.array([0.0, 0.005, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.08, 0.1, 0.15, 0.2, 0.3])


def steady_rim_speeds(terrain: str, commands: np.ndarray, seconds: float = 8.0) -> np.ndarray:
    """Mean rim speed per wheel (rows: commands) after ``seconds`` of a constant command on all wheels."""
    n = len(commands)
    batch = BatchRobot(n, terrain)
    u = np.repeat(commands[:, None], 4, axis=1)
    ticks = round(seconds / batch.params.control_dt_s)
    acc = np.zeros((n, 4))
    tail = ticks // 5
    for k in range(ticks):
        batch.step(u)
        if k >= ticks - tail:
            acc += batch.rim_speeds()
    return acc / tail


@pytest.mark.parametrize("terrain", ["asphalt", "soft"])
def test_steady_speed_rises_monotonically_with_command(terrain: str) -> None:
    speeds = steady_rim_speeds(terrain, COMMANDS).mean(axis=1)
    diffs = np.diff(speeds)
    assert np.all(diffs >= -1e-6), f"{terrain}: speed falls with command somewhere: {speeds}"
    moving = COMMANDS >= 0.02
    assert np.all(diffs[moving[1:]] > 0), f"{terrain}: speed does not rise above the deadband: {speeds}"
    # Negative commands mirror positive ones (same drive, reversed).
    reverse = steady_rim_speeds(terrain, -COMMANDS[COMMANDS >= 0.05]).mean(axis=1)
    assert np.all(reverse < 0)
    np.testing.assert_allclose(-reverse, speeds[COMMANDS >= 0.05], rtol=0.05)


@pytest.mark.parametrize("terrain", ["asphalt", "soft"])
def test_deadband_holds_the_robot_still(terrain: str) -> None:
    deadband = wheel_drives(RobotParams()).deadband
    small = np.array([0.0, 0.3, 0.6, 0.9]) * deadband.min()
    speeds = steady_rim_speeds(terrain, small, seconds=3.0)
    assert np.all(np.abs(speeds) < 1e-3), f"{terrain}: commands inside the deadband moved the robot: {speeds}"


def test_soft_soil_needs_more_command_than_asphalt_for_the_same_speed() -> None:
    for target in (0.1, 0.2, 0.3):
        needed = {}
        for terrain in ("asphalt", "soft"):
            lo, hi = 0.0, 0.2
            for _ in range(12):  # bisection on the body speed reached, to 0.2 / 2**12 = 5e-5 of command
                mid = 0.5 * (lo + hi)
                v = step_response(terrain, mid, 6.0).body_v_mps
                lo, hi = (mid, hi) if v < target else (lo, mid)
            needed[terrain] = (lo, hi)
        # Compared bracket to bracket: the least soft soil can need against the most asphalt can need.
        assert needed["soft"][0] > needed["asphalt"][1] * 1.01, f"target {target} m/s: {needed}"


@pytest.mark.parametrize("terrain", ["asphalt", "soft"])
def test_acceleration_of_the_heavy_body_stays_physical(terrain: str) -> None:
    """Even a full-command step cannot accelerate 6000 kg faster than traction allows."""
    mu = TERRAIN_PARAMS[terrain].traction_peak
    # Braking adds rolling resistance to traction.
    mu_brake = mu + TERRAIN_PARAMS[terrain].rolling_resistance
    for command in (0.1, 0.5, 1.0, -1.0):
        robot = SimRobot(terrain=terrain)
        v = [0.0]
        for _ in range(300):
            robot.step([command] * 4)
            v.append(robot.v)
        accel = np.diff(v) / robot.params.control_dt_s
        assert np.abs(accel).max() <= mu * GRAVITY_MPS2 * 1.02, (
            f"{terrain} u={command}: {np.abs(accel).max()}"
        )
        # and braking by the watchdog from that speed is bounded the same way
        for _ in range(300):
            robot.tick()
            v.append(robot.v)
        accel = np.diff(v) / robot.params.control_dt_s
        assert np.abs(accel).max() <= mu_brake * GRAVITY_MPS2 * 1.02


def test_opposite_side_commands_turn_in_place_slower_on_soft_soil() -> None:
    omegas = {}
    for terrain in ("asphalt", "soft"):
        r = step_response(terrain, -0.04, 15.0, command_right=0.04)
        assert abs(r.body_v_mps) < 0.02, f"{terrain}: a spin in place drifted at {r.body_v_mps} m/s"
        assert r.body_omega_radps > 0.03, f"{terrain}: the robot did not turn ({r.body_omega_radps} rad/s)"
        omegas[terrain] = r.body_omega_radps
    assert omegas["soft"] < 0.9 * omegas["asphalt"], omegas


def test_physics_converges_with_smaller_steps() -> None:
    finals = []
    for dt in (0.001, 0.0005):
        robot = SimRobot(RobotParams().with_physics_dt(dt), terrain="soft")
        for _ in range(300):
            robot.step([0.06, 0.05, 0.06, 0.05])
        finals.append([robot.v, robot.omega, robot.px, robot.py])
    np.testing.assert_allclose(finals[0], finals[1], rtol=1e-3, atol=1e-5)


def test_batch_and_scalar_backends_agree() -> None:
    rng = np.random.default_rng(3)
    u = rng.uniform(-0.1, 0.15, size=(400, 4))
    for terrain in ("asphalt", "soft"):
        single = SimRobot(terrain=terrain)
        batch = BatchRobot(2, [terrain, "asphalt"])
        for k in range(len(u)):
            single.step(u[k])
            batch.step(np.stack([u[k], np.zeros(4)]))
        np.testing.assert_allclose(batch.rim_speeds()[0], single.rim_speeds(), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(
            batch.truth()[0], list(vars(single.truth()).values()), rtol=1e-9, atol=1e-12
        )


def test_same_seed_gives_the_same_trajectory_and_noise() -> None:
    def run(seed: int) -> list[tuple[float, ...]]:
        robot = SimRobot(terrain="soft")
        robot.reset(seed=seed)
        out = []
        for k in range(200):
            obs, _ = robot.step([0.05 + 0.01 * np.sin(k / 20)] * 4)
            out.append(obs.wheel_speed_mps + (robot.px, robot.theta))
        return out

    assert run(7) == run(7)
    assert run(7) != run(8)


def test_watchdog_brakes_without_commands_and_releases_on_a_new_one() -> None:
    robot = SimRobot(terrain="asphalt")
    for _ in range(300):
        robot.step([0.06] * 4)
    assert robot.v > 0.2
    obs = None
    for _ in range(19):  # 0.19 s without a command: still driving
        obs = robot.tick()
    assert obs is not None and not obs.watchdog_tripped
    for _ in range(300):
        obs = robot.tick()
    assert obs.watchdog_tripped
    assert abs(robot.v) < 1e-3, "the watchdog did not stop the robot"
    robot.step([0.06] * 4)
    assert not robot.watchdog_tripped
    for _ in range(300):
        robot.step([0.06] * 4)
    assert robot.v > 0.2


def test_stuck_wheel_stops_and_drags_the_robot() -> None:
    robot = SimRobot(terrain="asphalt")
    robot.set_fault("wheel_stuck", 1)
    for _ in range(500):
        robot.step([0.05] * 4)
    rims = robot.rim_speeds()
    assert abs(rims[1]) < 1e-3, f"stuck wheel turns at {rims[1]} m/s"
    assert robot.theta < -0.01, "a seized right wheel should yaw the robot to the right"


def test_power_loss_wheel_freewheels_while_the_others_drive() -> None:
    robot = SimRobot(terrain="asphalt")
    robot.set_fault("wheel_power_loss", 2)
    for _ in range(500):
        robot.step([0.05] * 4)
    assert abs(robot.dp[2]) < 0.2e6, "a drive with no power still builds pressure"
    assert robot.v > 0.1, "the other three drives no longer move the robot"
    assert robot.rim_speeds()[2] > 0.1, "the unpowered wheel should roll with the robot"


def test_bad_inputs_are_rejected_with_clear_errors() -> None:
    robot = SimRobot()
    with pytest.raises(RobotError, match="4 drive commands"):
        robot.command([0.1, 0.1])
    with pytest.raises(RobotError, match="finite"):
        robot.command([0.1, float("nan"), 0.1, 0.1])
    with pytest.raises(RobotError, match="terrain"):
        SimRobot(terrain="ice")
    with pytest.raises(RobotError, match="shape"):
        BatchRobot(3).step(np.zeros((2, 4)))
    with pytest.raises(RobotError, match="wheel index"):
        robot.set_fault("wheel_stuck", 4)


def test_commands_are_saturated_to_the_admissible_range() -> None:
    a, b = SimRobot(), SimRobot()
    for _ in range(100):
        a.step([5.0] * 4)
        b.step([1.0] * 4)
    assert a.rim_speeds() == b.rim_speeds()


def test_the_four_drives_differ_a_little() -> None:
    drives = wheel_drives(RobotParams())
    for name in ("deadband", "lag_s", "q_max_m3ps"):
        values = getattr(drives, name)
        spread = values.std() / values.mean()
        assert 0.005 < spread < 0.3, f"{name}: relative spread {spread}"
