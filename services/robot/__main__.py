"""``goalreach service robot``: the simulated robot on the bus."""

from __future__ import annotations

import argparse
import os
import sys

from services.cliformat import service_parser
from services.robot.core import SimRobot
from services.robot.node import RobotNode
from shared.bus import Bus
from shared.exitcodes import ExitCode
from shared.runtime import serve
from shared.settings import TERRAINS, Settings, SettingsError

# The robots one simulator process runs (``goalreach up --robots N --shared-simulator``); read here, not in
# services.robot.fleet, so the single-robot process never loads that module.
ENV_ROBOTS = "GOALREACH_SIM_ROBOTS"


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or service_parser("goalreach service robot", __doc__)
    parser.add_argument("--terrain", choices=TERRAINS, help="overrides GOALREACH_TERRAIN")
    parser.add_argument("--seed", type=int, help="sensor-noise seed; overrides GOALREACH_SEED")
    parser.add_argument("--pose", default="0,0,0", help="initial x,y,theta in m, m, rad")
    parser.add_argument(
        "--robots",
        help="simulate these robots in this one process (comma-separated ids; default: "
        "GOALREACH_SIM_ROBOTS, else the one robot GOALREACH_ROBOT_ID); robot i gets seed + i",
    )
    parser.add_argument(
        "--wait-for",
        help="lockstep: services that must be alive before robot time runs (comma-separated; default: "
        "GOALREACH_ROBOT_WAIT_FOR, else actuator)",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        settings = Settings.from_env(os.environ)
        updates: dict[str, object] = {}
        if args.terrain:
            updates["terrain"] = args.terrain
        if args.seed is not None:
            updates["seed"] = args.seed
        settings = settings.with_updates(**updates)
        values = [float(v) for v in args.pose.split(",")]
        if len(values) != 3:
            raise SettingsError(f"--pose needs x,y,theta, got {args.pose!r}")
        pose = (values[0], values[1], values[2])
    except (SettingsError, ValueError) as exc:
        sys.stderr.write(f"goalreach service robot: {exc}\n")
        return ExitCode.BAD_INPUT
    wait_text = args.wait_for if args.wait_for is not None else settings.robot_wait_for
    wait_for = {s.strip() for s in wait_text.split(",") if s.strip()}

    robots_text = args.robots if args.robots is not None else os.environ.get(ENV_ROBOTS, "")
    if robots_text.strip():
        # Several robots in one process (services/robot/fleet.py), loaded only when asked for.
        from services.robot.fleet import ENV_CONFIGS, parse_configs, parse_robot_ids, serve_fleet

        try:
            robots = parse_robot_ids(robots_text)
            configs = parse_configs(os.environ.get(ENV_CONFIGS, ""), robots)
        except SettingsError as exc:
            sys.stderr.write(f"goalreach service robot: {exc}\n")
            return ExitCode.BAD_INPUT
        return serve_fleet(settings, robots, pose, wait_for, configs)

    def build(bus: Bus) -> RobotNode:
        robot = SimRobot(terrain=settings.terrain)
        robot.reset(seed=settings.seed, pose=pose)
        return RobotNode(bus, settings, robot, wait_for)

    return serve("robot", settings, build)


if __name__ == "__main__":
    sys.exit(main())
