"""``goalreach experiment run`` and ``goalreach experiment field``: closed-loop runs over the real bus."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

from services.cli import emit, markdown_table
from shared.exitcodes import BadInput, RunFailed
from shared.messages import FaultKind
from shared.settings import TERRAINS

log = logging.getLogger(__name__)

FAULT_CHOICES = [k.value for k in FaultKind if k != FaultKind.CLEAR]
# services/experiments/chaos.py's (repeated so that building the parser imports nothing heavy; a test keeps
# the two equal).
KILL_TARGETS = ("supervisor", "actuator", "planner", "localization", "mission", "router", "robot", "camera")
DEFAULT_KILLS = tuple(t for t in KILL_TARGETS if t != "camera")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fault-magnitude", type=float, help="m, rad or s by kind (default: per kind)")
    p.add_argument("--fault-duration", type=float, default=0.25, help="robot seconds; 0 = until cleared")
    p.add_argument("--profile", default="paper")
    p.add_argument(
        "--max-robot-s", type=float, help="stop after this much robot time (default: 120 s + 150 s per goal)"
    )
    p.add_argument(
        "--out", type=Path, help="folder for logs, plots and result.json (default: runs/experiment-...)"
    )
    p.add_argument(
        "--timing",
        action="store_true",
        help="add where the wall time goes: per-hop latencies (result 'timing')",
    )
    p.add_argument(
        "--localization",
        choices=["stereo", "standin"],
        default="standin",
        help="pose source: stereo (camera + visual odometry) or standin (ground truth + noise; default)",
    )
    p.add_argument(
        "--planner",
        choices=["paper", "governed", "baseline"],
        default="governed",
        help="paper (the paper's Q-table), governed (ours; default) or baseline (classical move-to-pose)",
    )
    p.add_argument(
        "--vision-backend",
        choices=["vo", "slam"],
        default="vo",
        help="with --localization stereo: vo (odometry) or slam (the SLAM back end)",
    )
    p.add_argument(
        "--park-heading",
        choices=["none", "start"],
        default="none",
        help="the safe site's parking heading: none (the paper's: no turn; default) or start (turn in place "
        "at the safe site to the heading the robot started with, where the SLAM can close its loop)",
    )
    p.add_argument("--json", action="store_true")


def register(commands: Any, groups: dict[str, Any]) -> None:
    p = groups["experiment"].add_parser(
        "run",
        help="a goal sequence over the real bus, in lockstep",
        description="Start the whole stack in lockstep, drive a goal sequence, report each goal's error.",
        epilog=RUN_EPILOG,
    )
    p.add_argument("--terrain", choices=TERRAINS, default="asphalt")
    p.add_argument(
        "--goals", required=True, help="'x,y;x,y;...' in metres; a leading minus needs no '=' (\"-3,6;3,9\")"
    )
    p.add_argument(
        "--fault", choices=FAULT_CHOICES, metavar="KIND", help=f"fault to inject: {', '.join(FAULT_CHOICES)}"
    )
    goal = p.add_mutually_exclusive_group()
    goal.add_argument(
        "--fault-goal-index",
        type=int,
        metavar="INDEX",
        help="inject on arrival at the goal of this 0-based index, as the API's at_goal_index",
    )
    goal.add_argument(
        "--fault-goal",
        type=int,
        metavar="N",
        help="deprecated, 1-based (the paper's goal N): the same as --fault-goal-index N-1",
    )
    _common(p)
    p.set_defaults(func=_run)

    p = groups["experiment"].add_parser(
        "field",
        help="the paper's field sequence of table 7 or 8",
        description="The paper's field goal sequence on asphalt or soft soil, with its fault, side by side "
        "with the paper's numbers.",
        epilog=FIELD_EPILOG,
    )
    p.add_argument("--terrain", choices=TERRAINS, default="asphalt")
    p.add_argument(
        "--fault",
        choices=[*FAULT_CHOICES, "none"],
        default="pose_jump",
        metavar="KIND",
        help="fault at the paper's goal 5 on asphalt, 6 on soft soil (index 4, 5); 'none' for a fault-free "
        f"run; one of {', '.join(FAULT_CHOICES)}",
    )
    _common(p)
    p.set_defaults(func=_field)

    p = groups["experiment"].add_parser(
        "realtime", help="the stack in real time: frames dropped and frame-to-pose latency per camera frame"
    )
    p.add_argument("--seconds", type=float, default=300.0, help="wall seconds of mission (default 300)")
    p.add_argument("--speed", type=float, default=1.0, help="robot seconds per wall second (default 1)")
    p.add_argument("--localization", choices=["stereo", "standin"], default="stereo", help="default stereo")
    p.add_argument("--terrain", choices=TERRAINS, default="asphalt")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("runs/realtime"), help="logs, timing, result.json")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_realtime)

    p = groups["experiment"].add_parser(
        "fleet", help="N robot stacks and one mission service in real time: deadlines, CPU, bus traffic per N"
    )
    p.add_argument("--robots", default="1,2,4,8,10", help="fleet sizes to run, e.g. 1,2,4,8,10")
    p.add_argument("--seconds", type=float, default=60.0, help="wall seconds measured per size (default 60)")
    p.add_argument("--speed", type=float, default=1.0, help="robot seconds per wall second (default 1)")
    p.add_argument("--terrain", choices=TERRAINS, default="asphalt")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("runs/fleet"), help="logs per size, result.json")
    p.add_argument(
        "--control-nice",
        type=int,
        default=None,
        metavar="N",
        help="run the control processes at nice N, e.g. -10 (needs root or CAP_SYS_NICE; default unchanged)",
    )
    p.add_argument(
        "--shared-simulator",
        action="store_true",
        help="one process simulates every robot (up --shared-simulator) instead of one process each",
    )
    p.add_argument(
        "--traffic-seconds",
        type=float,
        default=10.0,
        help="wall seconds of bus-traffic counting after each deadline window (default 10; 0: none)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_fleet)

    # -- goalreach experiment multihost (issue 14, items 3 and 4; services/experiments/multihost.py) --
    p = groups["experiment"].add_parser(
        "multihost",
        help="the secure stack on four network-namespace hosts: mission, tbf cap, partitions of the compute "
        "host and the robot computer, router restart, TLS cost (root)",
        description="Router, robot computer, compute and operator hosts in network namespaces, over TLS "
        "with the generated identities and ACL: the paper's asphalt mission through the HTTP API, the same "
        "with the compute link capped by tbf, a partition of the compute host, a partition of the robot "
        "computer, a router restart, and the TLS cost on pose-to-command latency.",
    )
    p.add_argument(
        "--parts",
        default="mission,tbf,partition,partition_robot,restart,tls",
        help="comma-separated parts to run: mission, tbf, partition (the compute host), partition_robot "
        "(the robot computer), restart, tls (default: all)",
    )
    p.add_argument("--speed", type=float, default=2.0, help="robot seconds per wall second (default 2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--terrain", choices=TERRAINS, default="asphalt")
    p.add_argument("--goals", type=int, help="only the first N goals of the sequence (default: all)")
    p.add_argument(
        "--tbf-rates", default="1000,200", help="compute-link caps in kbit/s, comma-separated (1000,200)"
    )
    p.add_argument("--tbf-burst", type=int, default=4096, help="tbf bucket depth in bytes (default 4096)")
    p.add_argument("--tbf-latency-ms", type=float, default=100.0, help="tbf queue limit in ms (default 100)")
    p.add_argument("--partition-s", type=float, default=6.0, help="robot seconds the link is down (6)")
    p.add_argument("--restart-down-s", type=float, default=3.0, help="wall seconds the router is dead (3)")
    p.add_argument("--tls-rounds", type=int, default=3, help="rounds of plain and secure (default 3)")
    p.add_argument("--tls-seconds", type=float, default=20.0, help="wall seconds measured per run (20)")
    p.add_argument(
        "--zenoh-retry",
        choices=["generated", "default"],
        default="generated",
        help="the services' reconnection period: as deploy init writes it, or Zenoh's default (to compare)",
    )
    p.add_argument("--out", type=Path, default=Path("runs/multihost"), help="logs per part, result.json")
    p.add_argument("--json", action="store_true", help="print one JSON object")

    def _multihost(args: argparse.Namespace) -> int:
        from services.experiments.multihost import cli_main

        return cli_main(args)

    p.set_defaults(func=_multihost)

    # -- goalreach experiment impair (issue 14 item 4; services/experiments/impair.py) --
    impair_rows = (  # the default matrix (README "The compute links behind the relay")
        "tcp;delay=10;delay=10,jitter=20;delay=50;delay=50,profile=slow_links;bw=20000;"
        "udp;udp,loss=0.01;udp,loss=0.05;delay=10,partition"
    )
    impair_epilog = """rows: ';' between rows, ',' between the items of a row; every item is optional:
  tcp | udp           Zenoh over TCP (default) or UDP on the three compute links
  delay=MS            one-way delay per direction (ms)
  jitter=MS           plus a uniform draw in [0, MS) per chunk / datagram (order kept)
  bw=B                cap of B bytes/s per direction and connection
  loss=P              drop each datagram with probability P, seeded (udp only)
  profile=NAME        parameter profile (shared/profiles/NAME.toml or a path), e.g. slow_links
  speed=S goals=N seed=K fault=KIND|none   override the flags for this row
  partition [partition_s=S]   cut the links while driving for S robot s (default 6), heal, acknowledge

examples:
  goalreach experiment impair --rows "udp;udp,loss=0.01;udp,loss=0.05"
  goalreach experiment impair --rows "delay=50;delay=50,profile=slow_links" --out runs/impair50 --json
  goalreach experiment impair --rows "delay=10,partition,partition_s=6" --speed 2

Each row takes 2-4 min of wall time at speed 1 with 2 goals; they run one after the other (real time: run
nothing heavy beside them). Progress per row goes to stderr; the table (or with --json one JSON object) to
stdout; result.json (rewritten after every row), impair.png and every stack's logs (row<i>/) to --out.
"""
    p = groups["experiment"].add_parser(
        "impair",
        help="the impairment matrix: compute links behind a relay (delay, jitter, cap, UDP loss, partition)",
        description="Each row runs the stand-in stack in real time with the compute services (localization, "
        "planner, supervisor) joining the router through a user-space relay, drives the first --goals "
        "asphalt goals and, after the last one, injects a pose fault through the API: mission completed, "
        "goal RMSE, false brakes (supervisor brakes before the fault + actuator stale-command episodes), "
        "robot time from the fault to the supervisor's BRAKE, wall time to zero drive output. A partition "
        "row instead cuts the links while driving, heals, acknowledges and resumes.",
        epilog=impair_epilog,
    )
    p.add_argument(
        "--rows",
        default=impair_rows,
        help="the rows, ';'-separated; each a ','-separated list of key=value and flags (see below)",
    )
    p.add_argument("--speed", type=float, default=1.0, help="robot seconds per wall second")
    p.add_argument("--goals", type=int, default=2, help="the first N goals of the asphalt sequence")
    p.add_argument("--seed", type=int, default=0, help="simulation, loss and jitter seed")
    p.add_argument("--profile", default="paper", help="parameter profile of every row unless it sets one")
    p.add_argument(
        "--fault",
        default="pose_jump",
        help="pose fault injected after each row's last goal (none: no fault)",
    )
    p.add_argument("--fault-magnitude", type=float, default=0.5, help="m or rad by kind")
    p.add_argument("--fault-duration", type=float, default=0.25, help="robot seconds the fault lasts")
    p.add_argument("--out", type=Path, default=Path("runs/impair"), help="logs per row, result.json, PNG")
    p.add_argument("--json", action="store_true", help="print one JSON object")

    def _impair(args: argparse.Namespace) -> int:
        from services.experiments.impair import ImpairSpec, RowSpecError, check_spec, parse_rows, run_matrix

        base = ImpairSpec(
            speed=args.speed,
            goals=args.goals,
            seed=args.seed,
            profile=args.profile,
            fault=None if args.fault == "none" else args.fault,
            fault_magnitude=args.fault_magnitude,
            fault_duration_s=args.fault_duration or None,
        )
        try:
            if args.speed <= 0:
                raise RowSpecError(f"--speed must be positive, got {args.speed:g}")
            check_spec(base)
            rows = parse_rows(args.rows, base)
        except RowSpecError as exc:
            raise BadInput(f"goalreach experiment impair: {exc}") from exc
        result = run_matrix(rows, args.out)
        emit(result, args.json, result["markdown"])
        return 0

    p.set_defaults(func=_impair)

    p = commands.add_parser(
        "chaos",
        help="the fail-safe campaign: kill each process, forged stamps, junk floods (README 'Fail safe')",
    )
    p.add_argument("--seed", type=int, default=0, help="draws the kill moments (default 0)")
    p.add_argument("--speed", type=float, default=2.0, help="real-time speed-up (default 2)")
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="kills, stamps and floods in lockstep instead of real time at --speed (the load scenario "
        "stays in real time)",
    )
    p.add_argument(
        "--vision",
        action="store_true",
        help="the camera and the stereo localization instead of the stand-in (kills, stamps, floods; the "
        "load scenario keeps the stand-in)",
    )
    p.add_argument("--terrain", choices=TERRAINS, default="asphalt")
    p.add_argument(
        "--kill",
        default=",".join(DEFAULT_KILLS),
        help="comma-separated processes to kill in turn, or 'none'; camera needs --vision (default "
        f"{','.join(DEFAULT_KILLS)})",
    )
    p.add_argument("--no-stamps", action="store_true", help="skip the forged-stamp scenario")
    p.add_argument("--no-flood", action="store_true", help="skip the junk-flood scenario")
    p.add_argument("--flood-rate", type=float, default=10_000.0, help="junk messages per second (1e4)")
    p.add_argument("--flood-seconds", type=float, default=2.0, help="how long the flood lasts (default 2)")
    p.add_argument(
        "--load",
        default="",
        help="comma-separated real-time speeds: the whole mission at each with a CPU hog on every core",
    )
    p.add_argument(
        "--control-nice",
        type=int,
        metavar="N",
        help="run the control processes at nice N (e.g. -10) above the load scenario's hogs (needs root "
        "or CAP_SYS_NICE; default: the hogs' own priority)",
    )
    p.add_argument("--out", type=Path, default=Path("runs/chaos"), help="logs and result.json")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_chaos)


RUN_EPILOG = """examples:
  goalreach experiment run --goals "-3,6;3,9"
  goalreach experiment run --goals "0,5;5,5" --fault pose_jump --fault-goal-index 1 --json
  goalreach experiment run --goals "0,8" --localization stereo --planner paper --out runs/try

Progress per goal reached goes to stderr; the table (or with --json one JSON object) to stdout.
"""
FIELD_EPILOG = """examples:
  goalreach experiment field                       asphalt, pose jump at the paper's goal 5 (index 4)
  goalreach experiment field --terrain soft --fault none
"""


def _spec(
    args: argparse.Namespace, goals: list[tuple[float, float]], fault: str | None, fault_goal: int | None
) -> Any:
    from services.experiments.runner import Spec
    from services.experiments.sequences import park_heading

    # The robot starts every run at the simulator's default pose, heading 0 (services/robot/__main__.py).
    return Spec(
        terrain=args.terrain,
        goals=goals,
        seed=args.seed,
        fault=fault,
        fault_goal=fault_goal,
        fault_magnitude=args.fault_magnitude,
        fault_duration_s=args.fault_duration or None,
        profile=args.profile,
        max_robot_s=args.max_robot_s,
        out_dir=args.out,
        timing=args.timing,
        localization=args.localization,
        planner=args.planner,
        vision_backend=args.vision_backend,
        park_heading_rad=park_heading(args.park_heading, 0.0),
    )


def _table(result: dict[str, Any]) -> str:
    rows = []
    for i, g in enumerate(result["goals"]):
        final = f"({g['final'][0]:.3f}, {g['final'][1]:.3f})" if g["final"] else "-"
        rows.append([i, f"({g['goal'][0]:.2f}, {g['goal'][1]:.2f})", final, g["error_m"], g["status"]])
    sr = result["safe_return"]
    if sr:
        rows.append(
            [
                "safe",
                "(0.00, 0.00)",
                f"({sr['final'][0]:.3f}, {sr['final'][1]:.3f})",
                sr["error_m"],
                "reached",
            ]
        )
    table = markdown_table(["goal index", "target", "final (pose frame)", "error (m)", "status"], rows)
    # Every table names what produced it (README: no figure is mislabelled as the paper's method).
    backend = f" ({result['vision_backend']})" if result.get("vision_backend") else ""
    head = (
        f"{result['terrain']}, seed {result['seed']}: planner {result['planner']}, localization "
        f"{result['localization']}{backend}, profile {result['profile']}\n\n"
    )
    tail = f"\nRMSE {result['rmse_m']} m (ground truth {result['rmse_truth_m']} m)"
    tail += f"; robot {result['robot_s']:.1f} s"
    tail += f" in {result['wall_s']:.1f} s wall ({result['speedup']:.1f}x)" if result["speedup"] else ""
    if result["fault"]:
        f = result["fault"]
        tail += f"\nfault {f['kind']} injected at {f['injected_at_s']} s, detected at {f['detected_at_s']} s"
        tail += f" ({f['detected_reason']})"
    if result.get("timing"):
        from services.experiments.timing import breakdown_table

        tail += "\n\n" + breakdown_table(result["timing"])
    return head + table + tail


def _write(result: dict[str, Any]) -> None:
    (Path(result["out_dir"]) / "result.json").write_text(json.dumps(result, indent=2))


def runner_fault_goal(args: argparse.Namespace) -> int | None:
    """The runner's goal number (1-based, as the paper counts) from ``--fault-goal-index`` (0-based, the
    convention of the API and the bus) or the deprecated 1-based ``--fault-goal``."""
    if args.fault_goal is not None:
        log.warning("--fault-goal N is deprecated (1-based): use --fault-goal-index %d", args.fault_goal - 1)
        return int(args.fault_goal)
    return int(args.fault_goal_index) + 1 if args.fault_goal_index is not None else None


def _run(args: argparse.Namespace) -> int:
    from services.experiments.runner import ExperimentError, run_experiment
    from services.experiments.sequences import parse_goals

    fault_goal = runner_fault_goal(args)
    try:
        goals = parse_goals(args.goals)
        if (args.fault is None) != (fault_goal is None):
            raise ValueError("--fault and --fault-goal-index go together")
        if fault_goal is not None and not 1 <= fault_goal <= len(goals):
            raise ValueError(f"--fault-goal-index must be between 0 and {len(goals) - 1}")
    except ValueError as exc:
        raise BadInput(f"goalreach experiment run: {exc}") from exc
    try:
        result = run_experiment(_spec(args, goals, args.fault, fault_goal))
    except ValueError as exc:
        raise BadInput(f"goalreach experiment run: {exc}") from exc
    except ExperimentError as exc:
        raise RunFailed(f"goalreach experiment run: {exc}") from exc
    if result.get("fault") and fault_goal is not None:
        result["fault"]["goal_index"] = fault_goal - 1
    _write(result)
    emit(result, args.json, _table(result))
    return 0


def _field(args: argparse.Namespace) -> int:
    from services.experiments.runner import ExperimentError, field_table, run_experiment
    from services.experiments.sequences import FIELD

    seq = FIELD[args.terrain]
    fault = None if args.fault == "none" else args.fault
    try:
        result = run_experiment(_spec(args, list(seq.goals), fault, seq.fault_goal if fault else None))
    except ValueError as exc:
        raise BadInput(f"goalreach experiment field: {exc}") from exc
    except ExperimentError as exc:
        raise RunFailed(f"goalreach experiment field: {exc}") from exc
    result["paper"] = {"finals": [list(p) for p in seq.paper_finals], "rmse_m": seq.paper_rmse_m}
    result["markdown"] = field_table(result, seq)
    _write(result)
    emit(result, args.json, result["markdown"] + "\n\n" + _table(result))
    return 0


def _num(value: Any, fmt: str = ".3f") -> str:
    return "n/a" if value is None or value != value else format(value, fmt)


def chaos_table(result: dict[str, Any]) -> str:
    """The campaign as the README's tables."""
    rows = []
    for k in result["kills"]:
        rows.append(
            [
                k["target"],
                _num(k["v_kill_mps"]),
                _num(k["distance_m"]),
                _num(k["goal_m"]),
                {True: "yes", False: "no", None: "n/a"}[k["within_goal"]],
                _num(k["zero_drive_after_s"], ".2f"),
                _num(k["rest_after_s"], ".2f"),
                k["braked_reason"] or "-",
                "yes" if k["resumed"] else "no",
                "yes" if k["mission_kept"] else "no",
                "; ".join(k["notes"]) or "",
            ]
        )
    text = markdown_table(
        [
            "killed",
            "v at kill (m/s)",
            "travelled after (m)",
            "goal (m)",
            "within",
            "to zero drive (s)",
            "to rest (s)",
            "supervisor after restart",
            "resumed after ack",
            "mission kept",
            "notes",
        ],
        rows,
    )
    st = result.get("stamps")
    if st:
        text += (
            f"\n\nforged stamps ({len(st['injected'])} messages, far future and 30 s back on every stream): "
            f"commands {st['commands_before_per_s']:.1f}/s before, {st['commands_after_per_s']:.1f}/s after; "
            f"brakes {st['brakes']}; robot still driving: {st['moving_after']}; dropped: {st['rejected']}"
        )
    fl = result.get("flood")
    if fl:
        text += (
            f"\n\nflood: {fl['sent']} junk messages ({fl['oversize_sent']} of 1 MiB) in {fl['seconds']} s "
            f"on every key; pose-to-command p50 {fl['pose_to_command_p50_ms']:.2f} ms, "
            f"p99 {fl['pose_to_command_p99_ms']:.2f} ms (T_s = 50 ms); brakes {fl['brakes']}; "
            f"RSS growth kB {fl['rss_growth_kb']}"
        )
    for ld in result.get("load", []):
        text += (
            f"\n\nload, speed {ld['speed']:g}, {ld['hogs']} CPU hogs, control nice "
            f"{ld.get('control_nice') if ld.get('control_nice') is not None else 'as the hogs'}: "
            f"completed {ld['completed']}, "
            f"robot {_num(ld['robot_s'], '.1f')} s in {_num(ld['wall_s'], '.1f')} s wall, "
            f"brakes {ld['brakes']}"
        )
    return text


def _chaos(args: argparse.Namespace) -> int:
    import sys

    from services.experiments.chaos import ChaosError, ChaosSpec, run_campaign

    kills = () if args.kill == "none" else tuple(k.strip() for k in args.kill.split(",") if k.strip())
    unknown = sorted(set(kills) - set(KILL_TARGETS))
    if unknown:
        raise SystemExit(f"goalreach chaos: unknown processes {', '.join(unknown)}")
    if "camera" in kills and not args.vision:
        raise SystemExit("goalreach chaos: --kill camera needs --vision (the stand-in stack has no camera)")
    spec = ChaosSpec(
        seed=args.seed,
        speed=args.speed,
        terrain=args.terrain,
        kills=kills,
        stamps=not args.no_stamps,
        flood=not args.no_flood,
        flood_rate_hz=args.flood_rate,
        flood_seconds=args.flood_seconds,
        out_dir=args.out,
        load_speeds=tuple(float(v) for v in args.load.split(",") if v.strip()),
        control_nice=args.control_nice,
        lockstep=args.lockstep,
        vision=args.vision,
    )
    try:

        def progress(text: str) -> None:
            sys.stderr.write(f"chaos: {text}\n")
            sys.stderr.flush()

        result = run_campaign(spec, progress=progress)
    except ChaosError as exc:
        raise SystemExit(f"goalreach chaos: {exc}") from exc
    result["markdown"] = chaos_table(result)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "result.json").write_text(json.dumps(result, indent=2, default=str))
    emit(result, args.json, result["markdown"])
    return 0


def _realtime(args: argparse.Namespace) -> int:
    from services.experiments.realtime import RealtimeError, RealtimeSpec, run_realtime

    spec = RealtimeSpec(
        seconds=args.seconds,
        speed=args.speed,
        localization=args.localization,
        terrain=args.terrain,
        seed=args.seed,
        out_dir=args.out,
    )
    try:
        result = run_realtime(spec)
    except RealtimeError as exc:
        raise SystemExit(f"goalreach experiment realtime: {exc}") from exc
    (args.out / "result.json").write_text(json.dumps(result, indent=2))
    rows = [[name, ms] for name, ms in result["stage_ms_median"].items()]
    table = markdown_table(["stage (median per frame)", "ms"], rows)
    table += (
        f"\n\n{result['localization']}, speed {result['speed']}, {result['seconds']:.0f} s: "
        f"{result['frames_produced']} frames, {result['poses']} poses, {result['frames_dropped']} dropped; "
        f"frame-to-pose p50 {result['frame_to_pose_ms_p50']:.1f} ms, "
        f"p99 {result['frame_to_pose_ms_p99']:.1f} ms, max {result['frame_to_pose_ms_max']:.1f} ms; "
        f"brakes {len(result['brakes'])} {result['brakes']}"
    )
    emit(result, args.json, table)
    return 0


def _fleet(args: argparse.Namespace) -> int:
    from services.experiments.fleet import FleetError, FleetSpec, parse_sizes, run_fleet, table

    try:
        sizes = parse_sizes(args.robots)
    except ValueError as exc:
        raise SystemExit(f"goalreach experiment fleet: {exc}") from exc
    spec = FleetSpec(
        robots=sizes,
        seconds=args.seconds,
        speed=args.speed,
        terrain=args.terrain,
        seed=args.seed,
        out_dir=args.out,
        control_nice=args.control_nice,
        shared_simulator=args.shared_simulator,
        traffic_s=args.traffic_seconds,
    )
    if not spec.traffic_s >= 0:
        raise SystemExit("goalreach experiment fleet: --traffic-seconds must be 0 or more")
    try:
        result = run_fleet(spec)
    except FleetError as exc:
        raise SystemExit(f"goalreach experiment fleet: {exc}") from exc
    (args.out / "result.json").write_text(json.dumps(result, indent=2))
    emit(result, args.json, table(result))
    return 0
