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
import math
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

# Packages whose ``cli`` module adds subcommands; a package that does not exist yet is skipped.
COMMAND_MODULES = (
    "services.robot.cli",
    "services.actuator.cli",
    "services.planner.cli",
    "services.localization.cli",
    "services.supervisor.cli",
    "services.experiments.cli",
    "services.mission.cli",
    "services.camera.cli",
)
# Verbs that group subcommands of several packages: ``goalreach train ffmap``, ``goalreach eval planner``.
GROUPS = ("robot", "train", "eval", "bench", "experiment")

Handler = Callable[[argparse.Namespace], int]


def emit(result: dict[str, Any], as_json: bool, table: str | None = None) -> None:
    """Print a result: one JSON object with ``--json``, else a readable table (or indented JSON)."""
    if as_json:
        sys.stdout.write(json.dumps(_finite(result)) + "\n")
    else:
        sys.stdout.write((table if table is not None else json.dumps(_finite(result), indent=2)) + "\n")
    sys.stdout.flush()


def _finite(value: Any) -> Any:
    # JSON has no NaN or infinity; report them as null rather than emit invalid JSON.
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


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
        return 2
    setup_logging(settings.log_level, "up")
    services = available_services()
    if args.only:
        wanted = [s.strip() for s in args.only.split(",") if s.strip()]
        unknown = sorted(set(wanted) - set(services))
        if unknown:
            sys.stderr.write(
                f"goalreach up: unknown services {', '.join(unknown)} (have {', '.join(services)})\n"
            )
            return 2
        services = [s for s in services if s in wanted]
    if settings.localization == "standin":
        services = [s for s in services if s != "camera"]  # nobody would look at its frames
    listen = None if args.no_router else (args.listen or settings.bus.connect[0])
    return up(settings, router_listen=listen, services=services)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="goalreach", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = commands.add_parser("router", help="run a Zenoh router")
    from services.router.__main__ import build_parser as router_parser

    router_parser(p)
    p.set_defaults(func=_cmd_router)

    p = commands.add_parser("service", help="run one service in the foreground")
    p.add_argument("name", help="robot, localization, planner, actuator, supervisor or mission")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="the service's own arguments")
    p.set_defaults(func=_cmd_service)

    p = commands.add_parser("up", help="start the router and every service; Ctrl-C stops all")
    p.add_argument("--lockstep", action="store_true", help="robot time advances as fast as the loop allows")
    p.add_argument("--speed", type=float, help="real-time mode: robot seconds per wall second")
    p.add_argument("--terrain", choices=["asphalt", "soft"])
    p.add_argument("--seed", type=int)
    p.add_argument("--listen", help="router endpoint (default: the first GOALREACH_ZENOH_CONNECT endpoint)")
    p.add_argument("--only", help="comma-separated subset of services to start")
    p.add_argument("--no-router", action="store_true", help="join an existing router instead of starting one")
    p.add_argument(
        "--localization",
        choices=["stereo", "standin"],
        help="pose source: stereo (camera + visual odometry, the default) or standin (no camera)",
    )
    p.set_defaults(func=_cmd_up)

    groups = {
        name: commands.add_parser(name, help=f"{name} commands").add_subparsers(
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
SIGNED_VALUE_OPTIONS = frozenset({"--goals"})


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


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(join_signed_values(list(sys.argv[1:] if argv is None else argv)))
    if not logging.getLogger().handlers:
        logging.basicConfig(
            level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr
        )
    handler: Handler = args.func
    return handler(args)


if __name__ == "__main__":
    sys.exit(main())
