# PYTHON_ARGCOMPLETE_OK (argcomplete completes `goalreach` from this module's parser)
"""``goalreach``: one entry point with a subcommand for every job (BRIEF section 8).

Each service package contributes its subcommands through a ``register(commands, groups)`` function in its
``cli`` module; handlers import their heavy dependencies lazily, so ``goalreach up`` never imports torch.
Every subcommand that reports numbers takes ``--json`` and then prints exactly one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from services.cliformat import finite

# Packages whose ``cli`` module adds subcommands; a package that does not exist yet is skipped.
COMMAND_MODULES = (
    "services.robot.cli",
    "services.actuator.cli",
    "services.planner.cli",
    "services.localization.cli",
    "services.experiments.cli",
    "services.mission.cli",
    "services.mission.client",
    "services.camera.cli",
    "services.deploy.cli",
)
# Verbs that group subcommands of several packages: ``goalreach train ffmap``, ``goalreach eval planner``.
GROUPS = ("robot", "train", "eval", "bench", "experiment")
GROUP_HELP = {
    "robot": "the simulated robot alone: its step response on either terrain",
    "train": "train the learned parts (the planner's Q-table, the four feedforward maps)",
    "eval": "score a trained artifact on fresh data (the shipped one unless told)",
    "bench": "measure one layer: tracking, training speed, bus round trips, vision",
    "experiment": "closed-loop runs of the whole stack over the bus, and the paper's tables",
}
DESCRIPTION = """\
Safe learned goal-reaching for a 6000 kg skid-steered robot: the simulated robot, localization,
planner, actuator control, safety supervisor and mission service as processes over Zenoh, and the
offline jobs that train, evaluate and reproduce the paper's tables."""
EPILOG = """examples:
  goalreach demo                                   the stack and the dashboard, one mission
  goalreach up                                     every service; Ctrl-C stops all
  goalreach experiment field --terrain soft        the paper's soft-soil sequence with its fault
  goalreach experiment run --goals "-3,6;3,9" --json
  goalreach SUBCOMMAND --help                      the options of one job, with their defaults

exit codes:
  0  ok
  1  the job ran and failed (an experiment's stack died, a run did not finish)
  2  usage error: unknown option, missing argument, value outside the choices
  3  bad input: the line parses but a value is refused (goal list, profile, file, GOALREACH_* setting)
  4  the Zenoh network cannot be joined (no router at GOALREACH_ZENOH_CONNECT)

With --json every result is one JSON object on stdout, and so is an error: {"error": {"code", "message"}}.
Shell completion (bash, zsh): eval "$(register-python-argcomplete goalreach)"
Goal indices are 0-based everywhere (CLI, API, bus): the paper's "goal 5" is index 4.
"""

Handler = Callable[[argparse.Namespace], int]


def emit(result: dict[str, Any], as_json: bool, table: str | None = None) -> None:
    """Print a result: one JSON object with ``--json``, else a readable table (or indented JSON)."""
    if as_json:
        sys.stdout.write(json.dumps(finite(result)) + "\n")
    else:
        sys.stdout.write((table if table is not None else json.dumps(finite(result), indent=2)) + "\n")
    sys.stdout.flush()


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A markdown table with floats printed to 4 significant digits."""

    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def _cmd_router(args: argparse.Namespace) -> int:
    from services.router.__main__ import main as router_main

    return router_main(args=args)


def _cmd_service(args: argparse.Namespace) -> int:
    from services.launcher import SERVICE_ORDER, module_exists

    name = args.name
    if name not in SERVICE_ORDER or not module_exists(f"services.{name}.__main__"):
        sys.stderr.write(f"goalreach service: no service {name!r} (known: {', '.join(SERVICE_ORDER)})\n")
        return 2
    module = importlib.import_module(f"services.{name}.__main__")
    result: int = module.main(args.rest)
    return result


def _cmd_up(args: argparse.Namespace) -> int:
    from services.launcher import available_services, up
    from shared.exitcodes import ExitCode
    from shared.runtime import setup_logging
    from shared.settings import Settings, SettingsError

    try:
        settings = Settings.from_env(os.environ)
        clock = {"mode": "lockstep" if args.lockstep else "realtime"}
        if args.speed is not None:
            clock["speed"] = args.speed
        updates: dict[str, object] = {"clock": clock}
        if args.terrain:
            updates["terrain"] = args.terrain
        if args.seed is not None:
            updates["seed"] = args.seed
        if args.listen:
            updates["bus"] = {"connect": [args.listen]}
        if args.planner is not None:
            updates["planner"] = args.planner
        if args.localization is not None:
            updates["localization"] = args.localization
        elif settings.localization == "auto":
            updates["localization"] = "stereo"
        if settings.state_dir is None:
            # The supervisor's latch must survive a restart of the supervisor (README "Fail safe").
            updates["state_dir"] = "runs/state"
        settings = settings.with_updates(**updates)
    except SettingsError as exc:
        sys.stderr.write(f"goalreach up: {exc}\n")
        return ExitCode.BAD_INPUT
    setup_logging(settings.log_level, "up")
    if args.control_nice is not None:
        os.environ["GOALREACH_CONTROL_NICE"] = str(args.control_nice)  # start_stack hands it to the children
    services = available_services()
    if args.only:
        wanted = [s.strip() for s in args.only.split(",") if s.strip()]
        unknown = sorted(set(wanted) - set(services))
        if unknown:
            sys.stderr.write(
                f"goalreach up: unknown services {', '.join(unknown)} (have {', '.join(services)})\n"
            )
            return ExitCode.USAGE  # a name outside the choices, as argparse would answer
        services = [s for s in services if s in wanted]
    if settings.localization == "standin":
        services = [s for s in services if s != "camera"]  # nobody would look at its frames
    listen = None if args.no_router else (args.listen or settings.bus.connect[0])
    if args.robots is not None:
        from services.launcher import LaunchError, parse_robots, secure_fleet_up

        try:
            robots = parse_robots(args.robots)
        except LaunchError as exc:
            sys.stderr.write(f"goalreach up: {exc}\n")
            return ExitCode.BAD_INPUT
        shared = bool(args.shared_simulator)
        if args.secure is not None:
            return secure_fleet_up(
                settings,
                args.secure,
                router_listen=listen,
                services=services,
                robots=robots,
                shared_simulator=shared,
            )
        return up(settings, router_listen=listen, services=services, robots=robots, shared_simulator=shared)
    if args.shared_simulator:
        sys.stderr.write("goalreach up: --shared-simulator simulates the robots of --robots; give --robots\n")
        return ExitCode.BAD_INPUT
    if args.secure is not None:
        from services.deploy.secure import secure_up

        return secure_up(settings, args.secure, router_listen=listen, services=services)
    return up(settings, router_listen=listen, services=services)


def _version() -> str:
    """The installed package's version (pyproject.toml), or "unknown" when run from a bare checkout."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("goalreach")
    except PackageNotFoundError:
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    from services.cliformat import Parser
    from shared.settings import TERRAINS

    parser = Parser(prog="goalreach", description=DESCRIPTION, epilog=EPILOG)
    parser.add_argument("--version", action="version", version=f"goalreach {_version()}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = commands.add_parser("router", help="run a Zenoh router")
    from services.router.__main__ import build_parser as router_parser

    router_parser(p)
    p.set_defaults(func=_cmd_router)

    p = commands.add_parser(
        "service",
        help="run one service in the foreground",
        description="Run one service of the stack in the foreground, e.g. on its own host; its settings "
        "come from the GOALREACH_* environment.",
        epilog="""examples:
  goalreach service supervisor
  GOALREACH_ZENOH_CONNECT=tcp/10.0.0.2:7447 goalreach service planner
  goalreach service mission --port 8080
  goalreach service planner --help                 that service's own options
""",
    )
    p.add_argument("name", help="robot, localization, planner, actuator, supervisor or mission")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="the service's own arguments")
    p.set_defaults(func=_cmd_service)

    p = commands.add_parser(
        "up",
        help="start the router and every service; Ctrl-C stops all",
        description="Start a Zenoh router and every service as separate processes; Ctrl-C stops all "
        "of them. Options left out take their GOALREACH_* setting.",
        epilog="""examples:
  goalreach up                                     real time, the dashboard at http://127.0.0.1:8080/
  goalreach up --lockstep --terrain soft --seed 3
  goalreach up --only router,robot,localization    a subset
  goalreach up --no-router --listen tcp/10.0.0.2:7447
""",
    )
    p.add_argument("--lockstep", action="store_true", help="robot time advances as fast as the loop allows")
    p.add_argument(
        "--speed",
        type=float,
        help="real-time mode: robot seconds per wall second (default: GOALREACH_SPEED, 1)",
    )
    p.add_argument(
        "--terrain",
        choices=TERRAINS,
        help="ground of the simulated robot (default: GOALREACH_TERRAIN, asphalt)",
    )
    p.add_argument("--seed", type=int, help="simulation and noise seed (default: GOALREACH_SEED, 0)")
    p.add_argument("--listen", help="router endpoint (default: the first GOALREACH_ZENOH_CONNECT endpoint)")
    p.add_argument("--only", help="comma-separated subset of services to start (default: all)")
    p.add_argument("--no-router", action="store_true", help="join an existing router instead of starting one")
    p.add_argument(
        "--robots",
        metavar="N|IDS",
        help="a fleet: N robots r1..rN, or comma-separated ids; one stack each, one mission service for all",
    )
    p.add_argument(
        "--shared-simulator",
        action="store_true",
        help="with --robots: one process simulates every robot (each its own world, keys, watchdog and, "
        "with --secure, identity) instead of one process per robot; the services above are unchanged",
    )
    p.add_argument(
        "--secure", nargs="?", const="", metavar="DIR", help="TLS, identities and ACL of DIR (default: fresh)"
    )
    p.add_argument(
        "--localization",
        choices=["stereo", "standin"],
        help="pose source: stereo (camera + visual odometry, the default) or standin (no camera)",
    )
    p.add_argument(
        "--planner",
        choices=["paper", "governed", "baseline"],
        help="the planner service's default: paper (the paper's Q-table), governed (ours, the default), "
        "baseline (classical move-to-pose); a mission may name its own",
    )
    p.add_argument(
        "--control-nice",
        type=int,
        metavar="N",
        help="run the control processes (router, robot, camera, localization, planner, supervisor, actuator) "
        "at nice N, e.g. -10 above other load (needs root or CAP_SYS_NICE; default: GOALREACH_CONTROL_NICE, "
        "unchanged)",
    )
    p.set_defaults(func=_cmd_up)

    groups = {
        name: commands.add_parser(name, help=GROUP_HELP[name], description=GROUP_HELP[name]).add_subparsers(
            dest=f"{name}_command", required=True, metavar="SUBCOMMAND"
        )
        for name in GROUPS
    }
    from services.launcher import module_exists

    for module_name in COMMAND_MODULES:
        if module_exists(module_name):
            importlib.import_module(module_name).register(commands, groups)
    return parser


# Options whose value may start with a minus sign: a goal list such as "-3,6;3,9" (the paper's first goal)
# would otherwise be taken for an option by argparse.
SIGNED_VALUE_OPTIONS = frozenset({"--goals", "--safe-site"})


def join_signed_values(argv: list[str]) -> list[str]:
    """``["--goals", "-3,6;3,9"]`` -> ``["--goals=-3,6;3,9"]``, so every form a user types parses."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        nxt = argv[i + 1] if i + 1 < len(argv) else None
        if arg in SIGNED_VALUE_OPTIONS and nxt is not None and nxt.startswith("-") and nxt[1:2].isdigit():
            out.append(f"{arg}={nxt}")
            i += 2
            continue
        out.append(arg)
        i += 1
    return out


def _complete(parser: argparse.ArgumentParser) -> None:
    """Answer the shell's completion request, if this run is one (argcomplete; nothing otherwise)."""
    try:
        import argcomplete
    except ImportError:  # an optional nicety: a missing package costs the completion only
        return
    argcomplete.autocomplete(parser)


def report_error(code: str, message: str, as_json: bool) -> None:
    """An error on stderr, and under ``--json`` also as ``{"error": {"code", "message"}}`` on stdout."""
    sys.stderr.write(message.rstrip() + "\n")
    if as_json:
        emit({"error": {"code": code, "message": message.strip()}}, True)


def main(argv: list[str] | None = None) -> int:
    from services.cliformat import UsageError
    from shared.exitcodes import CliError, ExitCode

    argv = join_signed_values(list(sys.argv[1:] if argv is None else argv))
    as_json = "--json" in argv
    parser = build_parser()
    _complete(parser)
    try:
        args = parser.parse_args(argv)
    except UsageError as exc:
        if not as_json:
            sys.stderr.write(exc.usage)
        report_error("usage", exc.message, as_json)
        return ExitCode.USAGE
    if not logging.getLogger().handlers:
        logging.basicConfig(
            level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr
        )
    handler: Handler = args.func
    try:
        return int(handler(args))
    except CliError as exc:
        report_error(exc.code, str(exc), as_json)
        return exc.exit_code
    except SystemExit as exc:
        # Handlers stop with SystemExit("goalreach x: what went wrong"): a failed run, reported alike.
        if isinstance(exc.code, str):
            report_error("failed", exc.code, as_json)
            return ExitCode.FAILED
        raise
    except Exception as exc:
        import zenoh

        if isinstance(exc, zenoh.ZError):
            report_error("bus_unreachable", f"goalreach: cannot join the Zenoh network: {exc}", as_json)
            return ExitCode.BUS_UNREACHABLE
        raise


if __name__ == "__main__":
    sys.exit(main())
