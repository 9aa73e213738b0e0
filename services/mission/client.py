"""``goalreach mission``: the running mission service's HTTP API at a terminal, for operators.

Every subcommand is one or a few requests to ``/api/v1`` (``/api/v1/robots/ID`` with ``--robot``):

| subcommand | request |
|---|---|
| ``submit`` | ``POST /missions`` (``--wait``: then follow it as ``status --wait`` does) |
| ``status [ID]`` | ``GET /missions/ID``, the newest without an id (``--wait``: poll until it ends) |
| ``list`` | ``GET /missions?limit=N`` |
| ``cancel ID`` | ``POST /missions/ID/cancel`` |
| ``ack`` | ``POST /supervisor/acknowledge`` |
| ``hold`` | ``POST /supervisor/hold`` |
| ``supervisor`` | ``GET /supervisor`` |

Results go to stdout (``--json``: the API's answer, one JSON object); progress of ``--wait`` goes to the log
on stderr. An answer of 4xx exits 3 (bad input), a service that cannot be reached (refused, timed out) or
answers 503 (a service it needs is not on the bus) exits 4, another 5xx exits 1; the error is the API's
``detail`` and ``message``, under ``--json`` ``{"error": {"code", "message", "status", "detail"}}``.

The defaults of ``--url`` and ``--token`` come from the settings the mission service itself reads
(:class:`services.mission.settings.MissionSettings`: ``GOALREACH_HTTP_PORT``, ``GOALREACH_API_TOKEN``,
the token file it generates when no token is set) and ``GOALREACH_MISSION_URL``, read only when needed.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from collections.abc import Callable, Mapping
from typing import Any, get_args
from urllib.parse import quote

from services.cli import emit, markdown_table
from shared.exitcodes import CliError, ExitCode
from shared.keys import check_id
from shared.messages import DEFAULT_GOAL_TOL_M, FailurePolicy, HoldCode, PlannerChoice

log = logging.getLogger("mission.client")

URL_ENV = "GOALREACH_MISSION_URL"
DEFAULT_PORT = 8080
DEFAULT_TIMEOUT_S = 10.0
DEFAULT_WAIT_TIMEOUT_S = 1800.0
DEFAULT_LIMIT = 10
POLL_S = 0.5
# A mission in one of these needs nobody but an operator: --wait stops following it.
END_STATES = ("awaiting_ack", "completed", "cancelled", "rejected", "failed")
HOLD_CODES: tuple[str, ...] = get_args(HoldCode)

EXIT_CODES = """exit codes:
  0  ok (with --wait: the mission completed)
  1  with --wait: it ended otherwise (awaiting_ack, cancelled, rejected, failed) or outlived --wait-timeout-s;
     the service answered 5xx other than 503
  2  usage error: unknown option, missing argument, a value outside the choices
  3  bad input: a --goals, --safe-site or --url that does not parse, a refused GOALREACH_* setting, or an
     answer 4xx: 401 no token, 403 wrong token, 404 no such mission or robot, 409 not in the robot's current
     state, 422 an invalid request (the service's message says what is wrong)
  4  the mission service cannot be reached (refused, no answer in --timeout-s), or it answered 503: a
     service the request needs is not on the bus (a hold: sent, but nothing confirms it)
  130  Ctrl-C while following with --wait: the mission goes on

With --json the result is one JSON object on stdout (the API's answer), and so is an error:
{"error": {"code", "message", "status", "detail"}}, code bad_input, failed, unavailable (503) or
service_unreachable; status and detail are the HTTP status and the API's stable detail.
"""
GROUP_EPILOG = (
    """examples:
  goalreach mission submit --goals "-3,6;3,9" --wait    a mission, followed until it ends
  goalreach mission status                              the newest mission, goal by goal
  goalreach mission list --limit 5
  goalreach mission hold --code person --detail "someone at the gate"
  goalreach mission ack                                 release the hold (or a latched brake)
  goalreach mission cancel m-1a2b3c
  goalreach mission supervisor --json
  GOALREACH_MISSION_URL=http://10.0.0.2:8080 GOALREACH_API_TOKEN=... goalreach mission list

"""
    + EXIT_CODES
)


# --- errors ---------------------------------------------------------------------------------------


class ClientError(CliError):
    """A request that failed; ``extra`` goes into the ``--json`` error object beside code and message."""

    def __init__(
        self, message: str, exit_code: ExitCode, code: str, extra: Mapping[str, Any] | None = None
    ) -> None:
        super().__init__(message)
        self.exit_code = exit_code
        self.code = code
        self.extra = dict(extra or {})


def bad_input(message: str) -> ClientError:
    return ClientError(message, ExitCode.BAD_INPUT, "bad_input")


def api_error(prog: str, method: str, path: str, status: int, body: Any, text: str) -> ClientError:
    """The API's error answer (``{"detail", "message"}``), said in words, with the exit code it maps to."""
    detail: Any = body.get("detail") if isinstance(body, dict) else None
    message = body.get("message") if isinstance(body, dict) else None
    if not message:
        if isinstance(detail, str):
            message = detail
        elif isinstance(detail, list):  # FastAPI's field errors without the service's summary
            message = "; ".join(
                f"{'.'.join(str(p) for p in e.get('loc', ()))}: {e.get('msg')}" for e in detail[:3]
            )
        else:
            message = " ".join(text.split())[:200] or "(empty answer)"
    code_text = detail if isinstance(detail, str) else "invalid" if status == 422 else ""
    head = f"{prog}: {method} {path}: {status}{' ' + code_text if code_text else ''}: {message}"
    if status in (401, 403):
        head += " (pass --token or set GOALREACH_API_TOKEN to the mission service's token)"
    extra = {"status": status, "detail": detail}
    if 400 <= status < 500:
        return ClientError(head, ExitCode.BAD_INPUT, "bad_input", extra)
    if status == 503:
        return ClientError(head, ExitCode.BUS_UNREACHABLE, "unavailable", extra)
    return ClientError(head, ExitCode.FAILED, "failed", extra)


# --- settings -------------------------------------------------------------------------------------


def default_url(env: Mapping[str, str]) -> str:
    """``GOALREACH_MISSION_URL``, else the mission service's port (``GOALREACH_HTTP_PORT``) on this host."""
    url = env.get(URL_ENV)
    if url:
        return url
    port = _mission_settings(env).http_port
    if port == 0:
        raise bad_input(
            "goalreach mission: GOALREACH_HTTP_PORT is 0 (the service picks a free port): pass --url or set "
            f"{URL_ENV}"
        )
    return f"http://127.0.0.1:{port}"


def default_token(env: Mapping[str, str]) -> str | None:
    """``GOALREACH_API_TOKEN``, else the token the service generated into its token file, if readable here."""
    settings = _mission_settings(env)
    if not settings.token_generated:
        return settings.api_token.get_secret_value()
    path = settings.token_file()
    try:
        token = path.read_text().strip()
    except OSError:
        return None
    log.debug("the API token of %s", path)
    return token or None


def _mission_settings(env: Mapping[str, str]) -> Any:
    from services.mission.settings import MissionSettings
    from shared.settings import SettingsError

    try:
        return MissionSettings.from_env(env)
    except SettingsError as exc:
        raise bad_input(f"goalreach mission: {exc}") from exc


def check_url(url: str) -> str:
    import httpx

    try:
        parsed = httpx.URL(url)
    except httpx.InvalidURL as exc:
        raise bad_input(f"goalreach mission: --url {url!r}: {exc}") from exc
    if parsed.scheme not in ("http", "https") or not parsed.host:
        raise bad_input(f"goalreach mission: --url {url!r} must be like http://HOST:PORT")
    return url.rstrip("/")


# --- the client -----------------------------------------------------------------------------------


class Client:
    """The mission service at ``url``: JSON in and out, the token on every mutating request."""

    def __init__(self, url: str, token: str | None, robot: str | None, timeout_s: float, prog: str) -> None:
        import httpx

        self.url = url
        self.prog = prog
        self.timeout_s = timeout_s
        self.prefix = "/api/v1" + (f"/robots/{robot}" if robot else "")
        self._token = token
        logging.getLogger("httpx").setLevel(logging.WARNING)  # a line per poll would drown the changes
        self._http = httpx.Client(base_url=url, timeout=timeout_s, headers={"Accept": "application/json"})

    def close(self) -> None:
        self._http.close()

    def get(self, path: str, params: Mapping[str, Any] | None = None) -> Any:
        return self.request("GET", path, params=params)[1]

    def post(self, path: str, body: Any = None) -> tuple[int, Any]:
        return self.request("POST", path, body=body)

    def request(
        self, method: str, path: str, body: Any = None, params: Mapping[str, Any] | None = None
    ) -> tuple[int, Any]:
        import httpx

        full = self.prefix + path
        headers = {"Authorization": f"Bearer {self._token}"} if method != "GET" and self._token else {}
        try:
            r = self._http.request(method, full, json=body, params=params, headers=headers)
        except httpx.TimeoutException as exc:
            raise ClientError(
                f"{self.prog}: the mission service at {self.url} did not answer {method} {full} within "
                f"{self.timeout_s:g} s ({type(exc).__name__}; --timeout-s)",
                ExitCode.BUS_UNREACHABLE,
                "service_unreachable",
                {"url": self.url},
            ) from exc
        except httpx.TransportError as exc:
            raise ClientError(
                f"{self.prog}: cannot reach the mission service at {self.url}: {exc or type(exc).__name__} "
                f"(is it running? --url or {URL_ENV})",
                ExitCode.BUS_UNREACHABLE,
                "service_unreachable",
                {"url": self.url},
            ) from exc
        answer: Any = None
        parsed = True
        try:
            answer = r.json() if r.content else None
        except ValueError:
            parsed = False
        if r.status_code >= 400:
            raise api_error(self.prog, method, full, r.status_code, answer, r.text)
        if not parsed:
            raise ClientError(
                f"{self.prog}: {method} {full}: {r.status_code}, but the answer is not JSON: is {self.url} "
                "the mission service?",
                ExitCode.FAILED,
                "failed",
                {"status": r.status_code},
            )
        return r.status_code, answer


# --- parser ---------------------------------------------------------------------------------------


def register(commands: Any, groups: dict[str, Any]) -> None:
    group = commands.add_parser(
        "mission",
        help="the running mission service from a terminal: submit, follow, hold, acknowledge, cancel",
        description="An HTTP client of the running mission service (goalreach up, goalreach service "
        "mission): submit a goal mission and follow it, list and show missions, hold the robot (an "
        "operator's stop), acknowledge, cancel, and show the supervisor's mode.",
        epilog=GROUP_EPILOG,
    )
    sub = group.add_subparsers(dest="mission_command", required=True, metavar="SUBCOMMAND")

    p = _add(
        sub,
        "submit",
        "submit a goal mission (POST /api/v1/missions)",
        "Submit a goal sequence; the supervisor executes it goal after goal. One mission per robot at a "
        "time: a second one is refused (409) until the first ends. Goal indices are 0-based.",
        """examples:
  goalreach mission submit --goals "-3,6;3,9"                 the paper's first two goals
  goalreach mission submit --goals "0,5;5,5" --on-failure hold --tol 0.2 --name yard
  goalreach mission submit --goals "3,3" --safe-site -1,0 --planner paper --wait
  goalreach mission submit --goals "0,40" --robot r2 --json
""",
    )
    p.add_argument("--goals", required=True, help="'x,y;x,y;...' in metres, world frame")
    p.add_argument(
        "--safe-site",
        default="0,0",
        metavar="X,Y",
        help="where the robot returns after a brake, m (negative values as typed: -1,0)",
    )
    p.add_argument(
        "--safe-heading",
        type=float,
        metavar="RAD",
        help="the safe site's parking heading: the robot turns there to face it (default: none, no turn)",
    )
    p.add_argument(
        "--tol", type=float, default=DEFAULT_GOAL_TOL_M, metavar="M", help="a goal is reached within this, m"
    )
    p.add_argument(
        "--on-failure",
        choices=[f.value for f in FailurePolicy],
        default=FailurePolicy.SAFE_RETURN.value,
        help="after a brake: return to the safe site, or hold where it stopped",
    )
    p.add_argument(
        "--planner",
        choices=[c.value for c in PlannerChoice],
        help="the planner for this mission (default: the planner service's own, GOALREACH_PLANNER)",
    )
    p.add_argument("--name", default="", help="a label for the mission, up to 64 characters (default: none)")
    _wait_options(p, "then follow the mission until it ends or awaits an acknowledge")
    p.set_defaults(func=_handler(_submit))

    p = _add(
        sub,
        "status",
        "one mission, goal by goal (GET /api/v1/missions/ID)",
        "Show a mission's state, reason and each goal's state, final position and error; without an id "
        "the newest mission.",
        """examples:
  goalreach mission status                          the newest mission
  goalreach mission status m-1a2b3c --json
  goalreach mission status --wait                   follow the newest until it ends
""",
    )
    p.add_argument("mission_id", nargs="?", metavar="MISSION_ID", help="the mission (default: the newest)")
    _wait_options(p, "follow the mission until it ends or awaits an acknowledge")
    p.set_defaults(func=_handler(_status))

    p = _add(
        sub,
        "list",
        "the latest missions, newest first (GET /api/v1/missions)",
        "List the robot's missions, newest first, with their state and goals reached.",
        """examples:
  goalreach mission list
  goalreach mission list --limit 50 --json
""",
    )
    p.add_argument("--limit", type=int, default=DEFAULT_LIMIT, metavar="N", help="show at most N (1-500)")
    p.set_defaults(func=_handler(_list))

    p = _add(
        sub,
        "cancel",
        "cancel a mission: the robot brakes to rest (POST .../cancel)",
        "Cancel a mission in progress: the robot brakes to rest and the mission ends as cancelled. Refused "
        "(409) for a mission that has ended, and while the robot is held.",
        """examples:
  goalreach mission cancel m-1a2b3c
  goalreach mission cancel "$(goalreach mission status --json | jq -r .id)"
""",
    )
    p.add_argument("mission_id", metavar="MISSION_ID", help="the mission to cancel (goalreach mission list)")
    p.set_defaults(func=_handler(_cancel))

    p = _add(
        sub,
        "ack",
        "acknowledge a latched robot at rest, or release a hold (POST /api/v1/supervisor/acknowledge)",
        "Acknowledge a latched robot at rest: the mission resumes after the aborted goal; a hold is "
        "released and the robot returns to what the hold interrupted. Refused (409) while it still brakes.",
        """examples:
  goalreach mission ack
  goalreach mission ack --mission-id m-1a2b3c --json
""",
    )
    p.add_argument("--mission-id", metavar="ID", help="the mission to acknowledge (default: the live one)")
    p.set_defaults(func=_handler(_ack))

    p = _add(
        sub,
        "hold",
        "hold the robot, an operator's stop (POST /api/v1/supervisor/hold)",
        "Hold the robot in any mode, with or without a mission: the supervisor brakes with the bounded "
        "deceleration and latches until 'goalreach mission ack'. A mission in progress awaits the "
        "acknowledge meanwhile; a cancel or a new mission is refused. Exit 4 when nothing confirms it.",
        """examples:
  goalreach mission hold
  goalreach mission hold --code person --detail "someone at the gate"
  goalreach mission hold --code obstacle --robot r2 --json
""",
    )
    p.add_argument("--code", choices=HOLD_CODES, default="operator", help="why the robot is held")
    p.add_argument(
        "--detail", default="", help="the operator's words, for the log, up to 256 characters (default: none)"
    )
    p.set_defaults(func=_handler(_hold))

    p = _add(
        sub,
        "supervisor",
        "the supervisor's mode, reason, rho, E, O and active goal (GET /api/v1/supervisor)",
        "Show the supervisor's latest state: mode (RUN, WARNING, BRAKE, SAFE_RETURN), reason, latch, "
        "rho = E / O and the active goal.",
        """examples:
  goalreach mission supervisor
  goalreach mission supervisor --robot r2 --json
""",
    )
    p.set_defaults(func=_handler(_supervisor))


def _add(sub: Any, name: str, help_text: str, description: str, examples: str) -> Any:
    p = sub.add_parser(name, help=help_text, description=description, epilog=examples + "\n" + EXIT_CODES)
    conn = p.add_argument_group("the mission service")
    conn.add_argument(
        "--url",
        help=f"the mission service's base URL (default: {URL_ENV}, else http://127.0.0.1:PORT, PORT "
        f"from GOALREACH_HTTP_PORT or {DEFAULT_PORT})",
    )
    conn.add_argument(
        "--token",
        help="bearer token of the mutating requests (default: GOALREACH_API_TOKEN, else the token file the "
        "service generated when none was set: GOALREACH_API_TOKEN_FILE, or next to GOALREACH_DB_PATH)",
    )
    conn.add_argument(
        "--robot",
        metavar="ID",
        help="a robot of a fleet service, /api/v1/robots/ID/... (default: the service's default robot)",
    )
    conn.add_argument(
        "--timeout-s",
        type=float,
        default=DEFAULT_TIMEOUT_S,
        metavar="S",
        help="wall s to wait for each answer",
    )
    p.add_argument("--json", action="store_true")
    return p


def _wait_options(p: Any, what: str) -> None:
    p.add_argument("--wait", action="store_true", help=f"{what}, each change on stderr")
    p.add_argument(
        "--wait-timeout-s",
        type=float,
        default=DEFAULT_WAIT_TIMEOUT_S,
        metavar="S",
        help="with --wait: stop following after this many wall s (exit 1)",
    )


Command = Callable[[argparse.Namespace, Client, str], int]


def _handler(command: Command) -> Callable[[argparse.Namespace], int]:
    """The subcommand with its client; a failed request reported as text, or as JSON under ``--json``."""

    def run(args: argparse.Namespace) -> int:
        prog = f"goalreach mission {args.mission_command}"
        try:
            if args.timeout_s <= 0:
                raise bad_input(f"{prog}: --timeout-s must be positive")
            if args.robot is not None:
                try:
                    check_id(args.robot, "--robot")
                except ValueError as exc:
                    raise bad_input(f"{prog}: {exc}") from exc
            url = check_url(args.url if args.url else default_url(os.environ))
            token = args.token if args.token else default_token(os.environ)
            client = Client(url, token, args.robot, args.timeout_s, prog)
            try:
                return command(args, client, prog)
            finally:
                client.close()
        except ClientError as exc:
            sys.stderr.write(str(exc).rstrip() + "\n")
            if args.json:
                emit({"error": {"code": exc.code, "message": str(exc).strip(), **exc.extra}}, True)
            return int(exc.exit_code)

    return run


# --- subcommands ----------------------------------------------------------------------------------


def _points(text: str, what: str, prog: str) -> list[tuple[float, float]]:
    from services.experiments.sequences import parse_goals

    try:
        return parse_goals(text)
    except ValueError as exc:
        raise bad_input(f"{prog}: {what}: {exc}") from exc


def _submit(args: argparse.Namespace, client: Client, prog: str) -> int:
    goals = _points(args.goals, "--goals", prog)
    safe = _points(args.safe_site, "--safe-site", prog)
    if len(safe) != 1:
        raise bad_input(f"{prog}: --safe-site must be one point 'x,y', not {args.safe_site!r}")
    body: dict[str, Any] = {
        "goals": [{"x": x, "y": y} for x, y in goals],
        "safe_site": {"x": safe[0][0], "y": safe[0][1]},
        "goal_tol_m": args.tol,
        "on_failure": args.on_failure,
        "name": args.name,
    }
    if args.safe_heading is not None:
        body["safe_site"]["heading_rad"] = args.safe_heading
    if args.planner is not None:
        body["planner"] = args.planner
    _, mission = client.post("/missions", body)
    log.info("mission %s submitted: %d goal%s", mission["id"], len(goals), "" if len(goals) == 1 else "s")
    if args.wait:
        return _follow(args, client, mission)
    emit(mission, args.json, mission_table(mission))
    return ExitCode.OK


def _status(args: argparse.Namespace, client: Client, prog: str) -> int:
    mission = _mission(client, args.mission_id, prog)
    if args.wait:
        return _follow(args, client, mission)
    emit(mission, args.json, mission_table(mission))
    return ExitCode.OK


def _mission(client: Client, mission_id: str | None, prog: str) -> Any:
    if mission_id:
        return client.get(f"/missions/{quote(mission_id, safe='')}")
    page = client.get("/missions", {"limit": 1})
    if not page["data"]:
        raise bad_input(f"{prog}: no mission yet on this robot")
    return page["data"][0]


def _list(args: argparse.Namespace, client: Client, prog: str) -> int:
    page = client.get("/missions", {"limit": args.limit})
    rows = [
        [
            m["id"],
            m["name"] or "-",
            m["state"],
            f"{m['goals_reached']}/{len(m['goals'])}",
            m["rmse_m"] if m["rmse_m"] is not None else "-",
            m["reason"] or "-",
            m["created_at"],
        ]
        for m in page["data"]
    ]
    table = markdown_table(["id", "name", "state", "reached", "RMSE m", "reason", "created"], rows)
    shown = f"{len(rows)} of {page['count']} missions" + (", newest first" if rows else "")
    emit(page, args.json, f"{table}\n{shown}" if rows else shown)
    return ExitCode.OK


def _cancel(args: argparse.Namespace, client: Client, prog: str) -> int:
    _, result = client.post(f"/missions/{quote(args.mission_id, safe='')}/cancel")
    emit(result, args.json, control_text(result))
    return ExitCode.OK


def _ack(args: argparse.Namespace, client: Client, prog: str) -> int:
    body = {"mission_id": args.mission_id} if args.mission_id else None
    _, result = client.post("/supervisor/acknowledge", body)
    emit(result, args.json, control_text(result))
    return ExitCode.OK


def _hold(args: argparse.Namespace, client: Client, prog: str) -> int:
    _, state = client.post("/supervisor/hold", {"code": args.code, "detail": args.detail})
    held = state["reason"] == "operator_hold" and state["latched"]
    head = (
        f"held ({args.code}): the robot brakes and stays latched until 'goalreach mission ack'"
        if held
        else f"hold ({args.code}) sent; the supervisor has not confirmed it yet: check 'goalreach mission "
        "supervisor'"
    )
    emit(state, args.json, f"{head}\n{supervisor_text(state)}")
    return ExitCode.OK


def _supervisor(args: argparse.Namespace, client: Client, prog: str) -> int:
    state = client.get("/supervisor")
    emit(state, args.json, supervisor_text(state))
    return ExitCode.OK


def _follow(args: argparse.Namespace, client: Client, mission: Any) -> int:
    """Poll the mission until it ends or awaits an acknowledge; log each change of it on stderr."""
    mid = mission["id"]
    deadline = time.monotonic() + args.wait_timeout_s
    state = ""
    goals: dict[int, str] = {}
    after_id = 0
    try:
        while True:
            if mission["state"] != state:
                state = mission["state"]
                reason = f" ({mission['reason']})" if mission["reason"] else ""
                log.info("mission %s: %s%s", mid, state, reason)
            for g in [*mission["goals"], mission["safe_site"]]:
                if goals.get(g["index"]) != g["state"]:
                    if g["index"] in goals or g["state"] != "pending":
                        log.info("%s: %s", goal_text(g), g["state"])
                    goals[g["index"]] = g["state"]
            page = client.get("/supervisor/transitions", {"mission_id": mid, "after_id": after_id})
            for t in reversed(page["data"]):
                after_id = max(after_id, t["id"])
                detail = f": {t['detail']}" if t["detail"] else ""
                log.info(
                    "supervisor %s -> %s (%s%s) at robot t = %.2f s",
                    t["from_mode"],
                    t["to_mode"],
                    t["reason"],
                    detail,
                    t["stamp_s"],
                )
            if state in END_STATES:
                break
            if time.monotonic() > deadline:
                log.error(
                    "mission %s is still %s after %g s (--wait-timeout-s)", mid, state, args.wait_timeout_s
                )
                emit(mission, args.json, mission_table(mission))
                return ExitCode.FAILED
            time.sleep(POLL_S)
            mission = client.get(f"/missions/{quote(mid, safe='')}")
    except KeyboardInterrupt:
        log.info("stopped following mission %s; it goes on", mid)
        emit(mission, args.json, mission_table(mission))
        return 130
    emit(mission, args.json, mission_table(mission))
    if state == "awaiting_ack":
        log.warning("mission %s awaits an acknowledge: 'goalreach mission ack' resumes it", mid)
    return ExitCode.OK if state == "completed" else ExitCode.FAILED


# --- text -----------------------------------------------------------------------------------------


def _xy(x: float, y: float) -> str:
    return f"({x + 0.0:g}, {y + 0.0:g})"  # + 0.0: -0.0 reads 0


def goal_text(g: Mapping[str, Any]) -> str:
    name = "safe site" if g["index"] == -1 else f"goal {g['index']}"
    text = f"{name} {_xy(g['x'], g['y'])}"
    if g.get("final"):
        text += f" final ({g['final']['x']:.3f}, {g['final']['y']:.3f})"
    if g.get("error_m") is not None:
        text += f" error {g['error_m']:.3f} m"
    return text


def mission_table(m: Mapping[str, Any]) -> str:
    rows: list[list[Any]] = []
    for g in [*m["goals"], m["safe_site"]]:
        if g["index"] == -1 and g["state"] == "pending":
            continue  # the safe site is only ever a goal after a brake
        final = f"({g['final']['x']:.3f}, {g['final']['y']:.3f})" if g.get("final") else "-"
        err = g["error_m"] if g.get("error_m") is not None else "-"
        rows.append(
            [
                "safe site" if g["index"] == -1 else g["index"],
                _xy(g["x"], g["y"]),
                g["state"],
                final,
                err,
            ]
        )
    name = f" {m['name']!r}" if m["name"] else ""
    reason = f", {m['reason']}" if m["reason"] else ""
    detail = f": {m['detail']}" if m["detail"] else ""
    rmse = f"{m['rmse_m']:.4f} m" if m["rmse_m"] is not None else "-"
    lines = [
        f"mission {m['id']}{name} on {m['robot_id']}: {m['state']}{reason}{detail}",
        f"planner {m['planner'] or 'default'}, on failure {m['on_failure']}, "
        f"tolerance {m['goal_tol_m']:g} m, created {m['created_at']}",
        markdown_table(["goal", "target (x, y)", "state", "final (x, y)", "error m"], rows),
        f"goals reached {m['goals_reached']} of {len(m['goals'])}, RMSE {rmse}",
    ]
    if m["state"] == "awaiting_ack":
        lines.append("awaiting an acknowledge: 'goalreach mission ack' resumes it")
    return "\n".join(lines)


def supervisor_text(s: Mapping[str, Any]) -> str:
    lines = [
        f"mode {s['mode']} ({s['reason'] or '-'}){', latched' if s['latched'] else ''}",
        f"rho {s['rho']:.3f} (E {s['E']:.3f} m, O {s['O']:.3f} m)",
    ]
    if s["mission_id"]:
        lines.append(f"mission {s['mission_id']}, goal index {s['goal_index']}, goals done {s['goals_done']}")
    else:
        lines.append("no mission")
    ag = s.get("active_goal")
    if ag and ag["active"]:
        where = "safe site" if ag["is_safe_site"] else f"goal {ag['goal_index']}"
        lines.append(
            f"active goal: {where} {_xy(ag['x'], ag['y'])}, planner {ag['planner'] or 'default'}, "
            f"approach {ag['attempt']}"
        )
    lines.append(f"robot t = {s['stamp_s']:.2f} s, state {s['age_s']:.2f} s old")
    return "\n".join(lines)


def control_text(r: Mapping[str, Any]) -> str:
    what = "acknowledge" if r["op"] == "acknowledge" else "cancel"
    target = f" of mission {r['mission_id']}" if r["mission_id"] else " (no mission)"
    if r["outcome"] == "accepted":
        head = f"{what}{target}: accepted"
    else:
        head = f"{what}{target}: sent; the supervisor has not answered yet ('goalreach mission status')"
    m = r.get("mission")
    return f"{head}\n{mission_table(m)}" if m else head
