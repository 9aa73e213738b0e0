"""``goalreach demo``: the whole stack, the paper's asphalt mission with a pose fault, the dashboard.

The demo starts a router on a free loopback port and every service (robot, localization, planner, actuator,
supervisor, mission) as separate processes, logging to files under ``runs/demo-<time>/``. When all of them
hold their liveliness tokens it submits the paper's asphalt sequence through the mission service's HTTP
API with a pose fault (a 0.5 m jump for 0.25 s) that fires on arrival at goal 5, the last, so the supervisor
brakes there and the robot returns to the safe site, as in the paper's table 7. It prints the
dashboard's URL (with the API token in the fragment, so the page's buttons work), logs each goal as it
ends, and prints the results table when the robot rests at the safe site. Then the stack keeps running for
the dashboard until Ctrl-C (``--exit-at-end`` stops it at once). Ctrl-C stops everything at any time.

Real time by default (``--speed F`` runs robot time F times faster; ``--lockstep`` as fast as the machine
allows). Numbers go to stdout (``--json``: one JSON object); progress goes to the log on stderr.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import secrets
import socket
import sys
import threading
import time
import urllib.error
import urllib.request
from datetime import datetime
from pathlib import Path
from typing import Any

from services.cli import emit, markdown_table
from services.experiments.sequences import FIELD, parse_goals
from shared.messages import POSE_FAULTS, FaultKind
from shared.net import free_port
from shared.settings import TERRAINS

log = logging.getLogger("demo")

# The pose faults of FaultKind but the announced correction (pose_correction), or none.
FAULT_KINDS = (
    *(k.value for k in FaultKind if k in POSE_FAULTS and k != FaultKind.POSE_CORRECTION),
    "none",
)
END_STATES = ("awaiting_ack", "completed", "cancelled", "rejected", "failed")
# A fault armed on arrival at the last goal acts after the mission completed: follow it this long (robot s).
WATCH_AFTER_COMPLETE_S = 10.0
# Measured: the whole stack with the camera and stereo localization keeps the camera's 20 Hz in real time on
# this 2-core machine (README "Vision in the loop", `goalreach experiment realtime`).
DEMO_LOCALIZATION = "stereo"
STALL_S = 15.0  # wall seconds without new robot time before the demo says so


class DemoError(RuntimeError):
    """The demo could not start the stack or the mission."""


def register(commands: Any, groups: dict[str, Any]) -> None:
    p = commands.add_parser(
        "demo",
        help="the whole stack and the paper's asphalt mission with a pose fault",
        description="Start every service, submit the paper's goal sequence through the mission API with a "
        "pose fault at its last goal, show it on the dashboard and print the results table.",
        epilog="""examples:
  goalreach demo                                   real time; open the printed dashboard URL
  goalreach demo --lockstep --exit-at-end --json   as fast as the machine allows, then stop
  goalreach demo --sequence soft --fault none
  goalreach demo --goals "-3,6;3,9" --fault-goal-index 0
""",
    )
    p.add_argument("--speed", type=float, default=1.0, help="robot seconds per wall second (default 1)")
    p.add_argument("--lockstep", action="store_true", help="robot time as fast as the machine allows")
    p.add_argument(
        "--port", type=int, default=None, help="dashboard port (default GOALREACH_HTTP_PORT or 8080)"
    )
    p.add_argument("--sequence", choices=sorted(FIELD), default="asphalt", help="the paper's goal sequence")
    p.add_argument("--goals", help="'x,y;x,y;...' in metres instead of the paper's sequence")
    p.add_argument("--terrain", choices=TERRAINS, help="default: the sequence's terrain")
    p.add_argument("--fault", choices=FAULT_KINDS, default="pose_jump", help="'none' for a fault-free run")
    goal = p.add_mutually_exclusive_group()
    goal.add_argument(
        "--fault-goal-index",
        type=int,
        metavar="INDEX",
        help="inject on arrival at the goal of this 0-based index, as the API's at_goal_index "
        "(default: the last, as in the paper)",
    )
    goal.add_argument(
        "--fault-goal",
        type=int,
        metavar="N",
        help="deprecated, 1-based (the paper's goal N): the same as --fault-goal-index N-1",
    )
    p.add_argument("--seed", type=int, help="simulation seed (default: GOALREACH_SEED, 0)")
    p.add_argument(
        "--localization",
        choices=["stereo", "standin"],
        default=DEMO_LOCALIZATION,
        help=f"pose source: stereo (camera + visual odometry) or standin (default {DEMO_LOCALIZATION})",
    )
    p.add_argument("--out", type=Path, help="folder for the logs and the database (default runs/demo-<time>)")
    p.add_argument("--timeout-s", type=float, default=1800.0, help="give up after this many wall seconds")
    p.add_argument("--exit-at-end", action="store_true", help="stop the stack once the results are printed")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object")
    p.set_defaults(func=_demo)


def _demo(args: argparse.Namespace) -> int:
    from services.launcher import SERVICE_ORDER, LaunchError, ProcessGroup, available_services, start_stack
    from services.mission.settings import MissionSettings
    from shared.exitcodes import ExitCode
    from shared.runtime import setup_logging, stop_event_on_signals
    from shared.settings import SettingsError

    goals = list(FIELD[args.sequence].goals)
    if args.goals:
        try:
            goals = parse_goals(args.goals)
        except ValueError as exc:
            sys.stderr.write(f"goalreach demo: --goals: {exc}\n")
            return ExitCode.BAD_INPUT
    # fault_goal counts from 1 (the paper's goal N); the options and the API count from 0.
    if args.fault_goal is not None:
        log.warning("--fault-goal N is deprecated (1-based): use --fault-goal-index %d", args.fault_goal - 1)
    fault_goal = args.fault_goal_index + 1 if args.fault_goal_index is not None else args.fault_goal
    fault_goal = fault_goal if fault_goal is not None else len(goals)
    if args.fault != "none" and not 1 <= fault_goal <= len(goals):
        sys.stderr.write(f"goalreach demo: --fault-goal-index must be between 0 and {len(goals) - 1}\n")
        return ExitCode.BAD_INPUT
    try:
        # The mission service's settings: its port and API token here, the stack's common settings below.
        mission_settings = MissionSettings.from_env(os.environ)
        settings = mission_settings.common
        clock: dict[str, object] = {"mode": "lockstep" if args.lockstep else "realtime", "speed": args.speed}
        updates: dict[str, object] = {
            "clock": clock,
            "terrain": args.terrain or args.sequence,
            "localization": args.localization,
        }
        if args.seed is not None:
            updates["seed"] = args.seed
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        updates["bus"] = {"connect": [endpoint]}
        settings = settings.with_updates(**updates)
    except SettingsError as exc:
        sys.stderr.write(f"goalreach demo: {exc}\n")
        return ExitCode.BAD_INPUT
    setup_logging(settings.log_level, "demo")
    port = args.port or mission_settings.http_port
    if not _port_free(port):
        sys.stderr.write(f"goalreach demo: port {port} is in use; pass --port\n")
        return ExitCode.BAD_INPUT
    services = available_services()
    # Every service but the camera must be installed.
    missing = [s for s in SERVICE_ORDER if s != "camera" and s not in services]
    if missing:
        sys.stderr.write(f"goalreach demo: these services are not installed yet: {', '.join(missing)}\n")
        return ExitCode.FAILED
    out = args.out or Path("runs") / f"demo-{datetime.now().strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    # The demo's own latch store: a fresh demo starts unlatched, a restarted supervisor within it does not.
    settings = settings.with_updates(state_dir=str(out / "state"))
    if args.localization == "standin":
        services = [s for s in services if s != "camera"]
    # GOALREACH_API_TOKEN, else a token of the demo's own, handed to the mission service below.
    configured = not mission_settings.token_generated
    token = mission_settings.api_token.get_secret_value() if configured else secrets.token_urlsafe(18)
    base = f"http://127.0.0.1:{port}"
    api = Api(base, token)

    stop = stop_event_on_signals(log, "stopping everything")  # the finally below stops the stack
    group = ProcessGroup()
    mission: dict[str, Any] | None = None
    code = 0
    try:
        log.info("starting router (%s) and %s; logs in %s", endpoint, ", ".join(services), out)
        start_stack(
            settings,
            group,
            router_listen=endpoint,
            services=services,
            extra_env={
                "GOALREACH_HTTP_PORT": str(port),
                "GOALREACH_HTTP_HOST": "127.0.0.1",
                "GOALREACH_API_TOKEN": token,
                "GOALREACH_DB_PATH": str(out / "mission.sqlite3"),
            },
            log_dir=str(out),
        )
        _wait_stack(api, settings.robot_id, group, stop, out)
        body: dict[str, Any] = {
            "name": f"demo {args.sequence}",
            "goals": [{"x": x, "y": y} for x, y in goals],
            "safe_site": {"x": 0.0, "y": 0.0},
        }
        if args.fault != "none":
            fault: dict[str, Any] = {
                "kind": args.fault,
                "trigger": {"type": "at_goal", "at_goal_index": fault_goal - 1},
            }
            if args.fault == "pose_jump":
                fault.update(magnitude=0.5, duration_s=0.25)
            body["faults"] = [fault]
        status, mission = api.call("POST", "/api/v1/missions", body)
        if status != 201 or mission is None:
            raise DemoError(f"the mission service refused the mission: {status} {mission}")
        url = f"{base}/#token={token}"
        if args.json:
            log.info("dashboard: %s", url)
        else:
            sys.stdout.write(f"dashboard: {url}\n")
            sys.stdout.flush()
        fault_text = f", {args.fault} at goal index {fault_goal - 1}" if args.fault != "none" else ""
        what = "custom goals" if args.goals else f"the paper's {args.sequence} sequence"
        log.info("mission %s: %d goals (%s%s)", mission["id"], len(goals), what, fault_text)
        watch = args.fault != "none" and fault_goal == len(goals)
        mission = _follow(api, mission["id"], group, stop, args.timeout_s, watch_after_complete=watch)
        if mission["state"] not in ("awaiting_ack", "completed"):
            code = 1
        if not stop.is_set():
            _report(mission, args.json)
        if not args.exit_at_end and not stop.is_set():
            log.info("the stack keeps running for the dashboard at %s; Ctrl-C stops everything", url)
            while not stop.wait(0.5):
                exited = group.first_exited()
                if exited is not None:
                    log.error("%s exited with code %d (logs in %s)", exited[0], exited[1], out)
                    break
    except (DemoError, LaunchError) as exc:
        log.error("%s", exc)
        code = 1
    except KeyboardInterrupt:
        stop.set()
    finally:
        group.stop()
    if stop.is_set() and mission is not None and mission["state"] not in END_STATES:
        _report(mission, args.json)  # interrupted: what there is so far
        code = 130
    return code


class Api:
    """A tiny JSON client of the mission service (the standard library only)."""

    def __init__(self, base: str, token: str) -> None:
        self.base = base
        self.token = token

    def call(self, method: str, path: str, body: object = None, timeout_s: float = 10.0) -> tuple[int, Any]:
        data = json.dumps(body).encode() if body is not None else None
        req = urllib.request.Request(self.base + path, data=data, method=method)
        req.add_header("Accept", "application/json")
        if data is not None:
            req.add_header("Content-Type", "application/json")
        if method != "GET":
            req.add_header("Authorization", f"Bearer {self.token}")
        try:
            with urllib.request.urlopen(req, timeout=timeout_s) as res:
                return res.status, json.loads(res.read() or b"null")
        except urllib.error.HTTPError as exc:
            return exc.code, json.loads(exc.read() or b"null")

    def get(self, path: str) -> Any | None:
        try:
            status, body = self.call("GET", path, timeout_s=5.0)
        except (OSError, ValueError):
            return None
        return body if status == 200 else None


def _wait_stack(api: Api, robot_id: str, group: Any, stop: threading.Event, out: Path) -> None:
    """Until the mission service answers and every service of the robot holds its token."""
    deadline = time.monotonic() + 120.0
    last = ""
    while not stop.wait(0.3):
        exited = group.first_exited()
        if exited is not None:
            raise DemoError(f"{exited[0]} exited with code {exited[1]} (logs in {out})")
        robot = api.get(f"/api/v1/robots/{robot_id}")
        ready = api.get("/api/v1/ready")
        if robot is not None and robot["healthy"] and ready is not None and ready["ready"]:
            log.info("all services are up")
            return
        if robot is None:
            waiting = "the mission service"
        elif robot["missing"]:
            waiting = ", ".join(robot["missing"])
        else:
            waiting = "the supervisor's first state"
        if waiting != last:
            log.info("waiting for %s", waiting)
            last = waiting
        if time.monotonic() > deadline:
            raise DemoError(f"services did not come up in 120 s: {waiting} (logs in {out})")
    raise DemoError("stopped before the stack was up")


def _follow(
    api: Api,
    mission_id: str,
    group: Any,
    stop: threading.Event,
    timeout_s: float,
    watch_after_complete: bool = False,
) -> dict[str, Any]:
    """Log goals and mode changes until the mission ends (or the robot waits at the safe site).

    ``watch_after_complete``: a fault is armed on arrival at the last goal, so a completed mission is
    followed on until the robot rests at the safe site, or for WATCH_AFTER_COMPLETE_S of robot time while
    the supervisor stays in RUN (the supervisor watches a completed mission's localization).
    """
    deadline = time.monotonic() + timeout_s
    completed_at_s: float | None = None
    seen: dict[int, str] = {}
    after_id = 0
    robot_s, robot_s_wall, stalled = -1.0, time.monotonic(), False
    mission: dict[str, Any] = {"id": mission_id, "state": "pending", "goals": []}
    while not stop.wait(0.5):
        got = api.get(f"/api/v1/missions/{mission_id}")
        if got is not None:
            mission = got
        # The transition log, not the latest state: a brake at rest lasts a single evaluation.
        log_page = api.get(f"/api/v1/supervisor/transitions?mission_id={mission_id}&after_id={after_id}")
        for t in reversed(log_page["data"]) if log_page is not None else []:
            if t["id"] > after_id:
                after_id = t["id"]
                log.info(
                    "supervisor %s -> %s (%s) at robot t = %.2f s",
                    t["from_mode"],
                    t["to_mode"],
                    t["reason"],
                    t["stamp_s"],
                )
        for g in [*mission["goals"], *([mission["safe_site"]] if "safe_site" in mission else [])]:
            if g["state"] != seen.get(g["index"]) and g["state"] in ("reached", "aborted", "unknown"):
                seen[g["index"]] = g["state"]
                name = "safe site" if g["index"] == -1 else f"goal {g['index'] + 1}"
                final = f"({g['final']['x']:.3f}, {g['final']['y']:.3f})" if g["final"] else "-"
                err = f"{g['error_m']:.3f} m" if g["error_m"] is not None else "-"
                log.info("%s (%g, %g) %s: final %s, error %s", name, g["x"], g["y"], g["state"], final, err)
        if mission["state"] in END_STATES:
            if not (watch_after_complete and mission["state"] == "completed"):
                return mission
            if mission.get("safe_site", {}).get("state") in ("reached", "aborted"):
                return mission
            sup = api.get("/api/v1/supervisor")
            completed_at_s = robot_s if completed_at_s is None else completed_at_s
            if sup is not None and sup["mode"] == "RUN" and robot_s > completed_at_s + WATCH_AFTER_COMPLETE_S:
                return mission
        frame = api.get("/api/v1/telemetry")
        now = time.monotonic()
        if frame is not None and frame["robot_s"] is not None and frame["robot_s"] != robot_s:
            robot_s, robot_s_wall, stalled = frame["robot_s"], now, False
        elif now - robot_s_wall > STALL_S and not stalled:
            stalled = True
            log.warning(
                "robot time has not advanced for %.0f s (at %.2f s): a service may be stuck", STALL_S, robot_s
            )
        exited = group.first_exited()
        if exited is not None:
            raise DemoError(f"{exited[0]} exited with code {exited[1]}")
        if time.monotonic() > deadline:
            log.error("the mission did not end within %.0f s", timeout_s)
            return mission
    return mission


def _report(mission: dict[str, Any], as_json: bool) -> None:
    rows: list[list[Any]] = []
    for g in mission.get("goals", []):
        rows.append(_row(str(g["index"] + 1), g))
    if "safe_site" in mission and mission["safe_site"]["state"] != "pending":
        rows.append(_row("safe site", mission["safe_site"]))
    rmse = mission.get("rmse_m")
    rows.append(["RMSE", "", "", rmse if rmse is not None else "-", ""])
    table = markdown_table(["goal", "target (x, y)", "final (x, y)", "error m", "state"], rows)
    table = f"mission {mission['id']}: {mission['state']}\n{table}"
    emit({"mission": mission, "rmse_m": rmse, "state": mission["state"]}, as_json, table)


def _row(name: str, g: dict[str, Any]) -> list[Any]:
    final = f"({g['final']['x']:.3f}, {g['final']['y']:.3f})" if g.get("final") else "-"
    err = g["error_m"] if g.get("error_m") is not None else "-"
    return [name, f"({g['x']:.3f}, {g['y']:.3f})", final, err, g["state"]]


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True
