"""The stop bounds of the robot-computer partition (services/experiments/multihost.py) against the simulated
robot itself: drive, let the watchdog trip (no more commands), and the speed and yaw rate fall under
1 cm/s and 0.01 rad/s within :func:`stop_bound_s` and :func:`yaw_stop_bound_s` of the trip, on both
terrains, driving straight, turning on the move and turning in place."""

from __future__ import annotations

import pytest

from services.experiments.chaos import STOPPED_V_MPS, STOPPED_W_RADPS
from services.experiments.multihost import stop_bound_s, yaw_stop_bound_s
from services.robot.core import SimRobot


@pytest.mark.parametrize("terrain", ["asphalt", "soft"])
@pytest.mark.parametrize(("left", "right"), [(0.3, 0.3), (0.2, 0.45), (-0.35, 0.35), (0.05, 0.08)])
def test_the_robot_stops_within_the_bounds_after_its_watchdog_trips(
    terrain: str, left: float, right: float
) -> None:
    robot = SimRobot(terrain=terrain)
    robot.reset(seed=0)
    u = [left, right, left, right]
    for _ in range(400):  # 4 s: the drives' steady state
        robot.step(u)
    truth = robot.truth()
    v0, w0 = abs(truth.v_mps), abs(truth.omega_radps)
    assert v0 > 0.05 or w0 > 0.05, (v0, w0)  # it moved
    rim = list(robot.observe().wheel_speed_mps)
    while not robot.tick().watchdog_tripped:  # no more commands: the watchdog trips
        pass
    t_trip = robot.time_s
    v_bound = stop_bound_s(rim, v0, terrain)
    w_bound = yaw_stop_bound_s(rim, w0, terrain)
    v_stop = w_stop = None
    while robot.time_s - t_trip < 5.0 and (v_stop is None or w_stop is None):
        robot.tick()
        t = robot.truth()
        if v_stop is None and abs(t.v_mps) < STOPPED_V_MPS:
            v_stop = robot.time_s - t_trip
        if w_stop is None and abs(t.omega_radps) < STOPPED_W_RADPS:
            w_stop = robot.time_s - t_trip
    assert v_stop is not None and v_stop <= v_bound, (v_stop, v_bound)
    assert w_stop is not None and w_stop <= w_bound, (w_stop, w_bound)


def test_the_yaw_bound_grows_with_the_yaw_rate_and_is_the_flow_alone_below_the_threshold() -> None:
    rim = [0.3, 0.3, 0.3, 0.3]
    low = yaw_stop_bound_s(rim, 0.5 * STOPPED_W_RADPS, "asphalt")
    assert low == yaw_stop_bound_s(rim, 0.0, "asphalt")
    assert low < yaw_stop_bound_s(rim, 0.1, "asphalt") < yaw_stop_bound_s(rim, 0.3, "asphalt")
