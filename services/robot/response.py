"""Step response of the simulated robot: the same constant command on all wheels from rest."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.robot.core import SimRobot


@dataclass(frozen=True)
class Response:
    terrain: str
    command: float
    command_right: float
    seconds: float
    steady_speed_mps: list[float]
    rise_time_s: float | None
    body_v_mps: float
    body_omega_radps: float

    def as_dict(self) -> dict[str, object]:
        return {
            "terrain": self.terrain,
            "command": self.command,
            "command_right": self.command_right,
            "seconds": self.seconds,
            "steady_speed_mps": self.steady_speed_mps,
            "rise_time_s": self.rise_time_s,
            "body_v_mps": self.body_v_mps,
            "body_omega_radps": self.body_omega_radps,
        }


def step_response(
    terrain: str, command: float, seconds: float, command_right: float | None = None, seed: int = 0
) -> Response:
    """Drive from rest with ``command`` on the left wheels (and ``command_right`` on the right, default the
    same) for ``seconds``. Steady values are means over the last fifth of the run (noise-free rim speeds);
    the rise time is 10 % to 90 % of the steady mean rim speed, None when the robot does not move."""
    if seconds <= 0:
        raise ValueError("seconds must be positive")
    right = command if command_right is None else command_right
    robot = SimRobot(terrain=terrain)
    robot.reset(seed=seed)
    ticks = max(1, round(seconds / robot.params.control_dt_s))
    rims = np.zeros((ticks, 4))
    body = np.zeros((ticks, 2))
    u = [command, right, command, right]
    for k in range(ticks):
        robot.step(u)
        rims[k] = robot.rim_speeds()
        body[k] = (robot.v, robot.omega)
    tail = max(1, ticks // 5)
    steady = rims[-tail:].mean(axis=0)
    mean_abs = np.abs(rims).mean(axis=1)
    final = float(np.abs(steady).mean())
    rise: float | None = None
    if final > 1e-3:
        t10 = int(np.argmax(mean_abs >= 0.1 * final))
        t90 = int(np.argmax(mean_abs >= 0.9 * final))
        rise = (t90 - t10) * robot.params.control_dt_s
    return Response(
        terrain=terrain,
        command=command,
        command_right=right,
        seconds=ticks * robot.params.control_dt_s,
        steady_speed_mps=[float(v) for v in steady],
        rise_time_s=rise,
        body_v_mps=float(body[-tail:, 0].mean()),
        body_omega_radps=float(body[-tail:, 1].mean()),
    )
