"""``goalreach service planner``: the frozen Q-learning planner on the bus."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from services.planner.env import PlannerError
from services.planner.node import PlannerNode
from services.planner.policy import (
    DEFAULT_PLANNER_PROFILE,
    PlannerCore,
    find_shipped_table,
    load_policy,
    planner_profile,
)
from shared.bus import Bus
from shared.params import ParamsError, load_params
from shared.runtime import serve
from shared.settings import Settings, SettingsError

log = logging.getLogger("goalreach.planner")


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="goalreach service planner", description=__doc__)
    parser.add_argument(
        "--qtable",
        type=Path,
        default=Path(os.environ["GOALREACH_PLANNER_QTABLE"])
        if os.environ.get("GOALREACH_PLANNER_QTABLE")
        else None,
        help="Q-table .npz (default: GOALREACH_PLANNER_QTABLE, else the shipped table of the profile)",
    )
    parser.add_argument(
        "--profile",
        default=os.environ.get("GOALREACH_PLANNER_PROFILE") or None,
        help="the planner's parameter profile (default: GOALREACH_PLANNER_PROFILE, else GOALREACH_PROFILE "
        f"where it changes the planner, else {DEFAULT_PLANNER_PROFILE})",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        settings = Settings.from_env(os.environ)
        params = load_params(planner_profile(args.profile, settings.profile))
        path = args.qtable or find_shipped_table(params)
        policy = load_policy(params, path)
    except (SettingsError, ParamsError, PlannerError, OSError) as exc:
        sys.stderr.write(f"goalreach service planner: {exc}\n")
        return 2

    def build(bus: Bus) -> PlannerNode:
        log.info("planner: profile %s, Q-table %s", params.name, path)
        return PlannerNode(bus, settings, PlannerCore(policy))

    return serve("planner", settings, build)


if __name__ == "__main__":
    sys.exit(main())
