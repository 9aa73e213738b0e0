"""``goalreach experiment fleet``: how many robots run in real time on this machine, and what each costs.

For each fleet size N: ``goalreach up --robots N`` in real time at ``speed`` with the stand-in localization
(robot, localization, planner, actuator and supervisor per robot, one mission service, one router), the
paper's asphalt sequence sent to every robot through the mission service's API, then ``seconds`` of wall
time measured. No fault is injected, so every guard that trips is a missed deadline.

A robot **missed a deadline** when, inside the window (which opens ``warmup_s`` after the missions were
sent), any of these happened. Each is counted inside the stack, where it happens, so the observer's own
delays cannot cause one:

- ``late``: a supervisor evaluation more than one period late: its command was put more than T_s = 0.05 s
  of wall time after the robot put the ground truth of the same stamp (the whole sensor-to-command chain:
  robot -> localization -> planner -> supervisor), from the services' timing records (``shared.bus``
  ``Recorder``, monotonic clock, one per host);
- ``skipped``: an evaluation that never happened: two consecutive commands put by the supervisor more than
  1.5 T_s apart in robot time (it evaluates once per reference, every T_s);
- ``stale``: the actuator's staleness guard braked (no fresh supervisor command, more than 3 T_s old), one
  count per episode (its "no fresh command" warning);
- ``watchdog``: the robot's command watchdog tripped (no wheel command for 0.2 s of robot time): the
  robot's own "command watchdog tripped" warning, one per rising edge, naming the robot;
- ``resync``: the robot's real-time loop fell more than 50 ticks (0.5 s) behind the wall clock and dropped
  the backlog ("resynchronising" warning; with the shared simulator one line names every robot it held
  back, and each of them counts it);
- ``brakes``: a supervisor transition to BRAKE (no fault was injected, so every brake is a missed deadline
  of the pose or reference stream), heard on the transition events.

Reported beside it: the sensor-to-command latency p50 / p99 / max, and the robot-time rate (robot seconds
per wall second; 1.0 at speed 1 means the simulation kept up).

Traffic: a wildcard subscriber on ``goalreach/**`` counts every message put on the router and its bytes
(payload only: Zenoh adds a few bytes of framing per message) per robot and topic, in a window of its own
(``traffic_s``) *after* the deadline window: it hears every message of every robot, so the router sends
each message once more and one Python process decodes them all (at 10 robots 3,400 messages a second),
load that would otherwise fall inside the window it measures. The deadline window hears only the
transition events. The router's ingress is what it counts; its egress is each message times the sessions
that subscribe to it, which the contract table (``services/deploy/acl.py``) gives per topic. CPU: the busy
share of the machine's cores from ``/proc/stat`` and, per process of the stack, its user + system time
from ``/proc/<pid>/stat``, in cores; with the shared simulator (``shared_simulator``: one process
simulates every robot, :mod:`services.robot.fleet`) its CPU is shared out evenly among the robots in
"cores per robot". The machine may be shared: the 1-minute load average before and after each run goes
in the result.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import statistics
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from services.deploy.acl import CONTRACT
from services.experiments.sequences import FIELD
from services.experiments.timing import read_timing
from services.launcher import ROBOT_SERVICES, LaunchError, ProcessGroup, start_stack
from services.robot.node import RESYNC_LINE, WATCHDOG_LINE
from shared.bus import AliveSet, Bus, open_session
from shared.keys import Topic
from shared.net import free_port
from shared.priority import ENV_CONTROL_NICE
from shared.settings import Settings

log = logging.getLogger(__name__)

# Each robot's stack, with the stand-in localization (no camera).
STACK = tuple(s for s in ROBOT_SERVICES if s != "camera")
T_S = 0.05  # the supervisor's sampling period (paper table), s of robot time
SKIP_FACTOR = 1.5
STALE_LINE = "no fresh command"
# "<robot id>: command watchdog tripped at ..." (services/robot/node.py), in the robot's log.
WATCHDOG_RE = re.compile(rf"(\S+): {re.escape(WATCHDOG_LINE)}")
# "... resynchronising (r1, r2)": the robots one pacing loop held back.
RESYNC_RE = re.compile(rf"{re.escape(RESYNC_LINE)} \(([^)]*)\)")
TOKEN = "fleet-experiment-token"
CLK_TCK = os.sysconf("SC_CLK_TCK")


class FleetError(RuntimeError):
    """The stack did not come up, or a process died during the run."""


@dataclass
class FleetSpec:
    robots: list[int] = field(default_factory=lambda: [1, 2, 4, 8, 10])
    seconds: float = 60.0
    speed: float = 1.0
    terrain: str = "asphalt"
    seed: int = 0
    out_dir: Path = Path("runs/fleet")
    warmup_s: float = 5.0
    # Nice level of the control processes (shared.priority.CONTROL_PROCESSES), None = unchanged: with -10
    # the control loop runs ahead of the mission service and the observer when the cores are contended.
    control_nice: int | None = None
    # One process simulates every robot (goalreach up --robots N --shared-simulator) instead of one each.
    shared_simulator: bool = False
    # Wall seconds of traffic counting after the deadline window (module docstring); 0 = none.
    traffic_s: float = 10.0


@dataclass
class _RobotObs:
    """What the observer heard of one robot: brakes inside the deadline window, traffic in its own."""

    messages: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    bytes: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    brakes: int = 0


class Observer:
    """Brakes from the transition events (:meth:`on_transition`), and traffic per robot and topic from a
    wildcard subscriber (:meth:`on_sample`, declared only for the traffic window)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.counting = False
        self.robots: dict[str, _RobotObs] = defaultdict(_RobotObs)
        self.traffic: dict[str, _RobotObs] = defaultdict(_RobotObs)

    @staticmethod
    def _split(sample: Any) -> tuple[str, str] | None:
        parts = str(sample.key_expr).split("/")
        if len(parts) < 3 or parts[1] == "@":
            return None
        return parts[1], parts[2]

    def on_transition(self, sample: Any) -> None:
        where = self._split(sample)
        if where is None:
            return
        try:
            brake = json.loads(sample.payload.to_bytes()).get("to_mode") == "BRAKE"
        except ValueError:
            return
        with self.lock:
            if self.counting and brake:
                self.robots[where[0]].brakes += 1

    def on_sample(self, sample: Any) -> None:
        where = self._split(sample)
        if where is None:
            return
        size = len(sample.payload)
        with self.lock:
            obs = self.traffic[where[0]]
            obs.messages[where[1]] += 1
            obs.bytes[where[1]] += size

    def start(self) -> None:
        with self.lock:
            self.robots.clear()
            self.counting = True

    def stop(self) -> dict[str, _RobotObs]:
        with self.lock:
            self.counting = False
            return dict(self.robots)

    def take_traffic(self) -> dict[str, _RobotObs]:
        with self.lock:
            out = dict(self.traffic)
            self.traffic = defaultdict(_RobotObs)
            return out


def _loadavg() -> float:
    return float(Path("/proc/loadavg").read_text().split()[0])


def _cpu_times() -> tuple[int, int]:
    """(busy, total) jiffies of all cores since boot."""
    values = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = values[3] + values[4]
    total = sum(values[:8])
    return total - idle, total


def _proc_cpu_s(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def _count_lines(paths: list[Path], needle: str) -> dict[str, int]:
    """Per log file (process name): lines containing ``needle``."""
    out: dict[str, int] = {}
    for p in paths:
        try:
            out[p.stem] = sum(needle in line for line in p.read_text(errors="replace").splitlines())
        except OSError:
            out[p.stem] = 0
    return out


def robot_log_counts(paths: list[Path]) -> dict[str, dict[str, int]]:
    """Per robot id: watchdog trips and resynchronisations in the robot simulators' logs (``robot.log`` of
    the shared simulator, or ``robot.<id>.log`` each), from the robot named in each line."""
    out: dict[str, dict[str, int]] = defaultdict(lambda: {"watchdog": 0, "resync": 0})
    for p in paths:
        if p.stem != "robot" and not p.stem.startswith("robot."):
            continue
        try:
            lines = p.read_text(errors="replace").splitlines()
        except OSError:
            continue
        for line in lines:
            if (m := WATCHDOG_RE.search(line)) is not None:
                out[m.group(1)]["watchdog"] += 1
            elif (m := RESYNC_RE.search(line)) is not None:
                for rid in m.group(1).split(","):
                    out[rid.strip()]["resync"] += 1
    return dict(out)


def loop_timing(record_dir: Path, t0: float, t1: float) -> dict[str, Any]:
    """One robot's supervisor evaluations inside the wall window [t0, t1] (monotonic), from its records.

    ``late``: commands put more than T_s after the truth of their stamp; ``skipped``: gaps of more than
    1.5 T_s between consecutive command stamps; latency percentiles in ms; the robot-time rate.
    """
    truth_put = ("robot", "put", "truth")
    command_put = ("supervisor", "put", "command")
    commands: list[tuple[int, float]] = []
    latencies: list[float] = []
    for stamp_ms, ev in read_timing(record_dir).items():
        put = ev.get(command_put)
        if put is None or not t0 <= put <= t1:
            continue
        commands.append((stamp_ms, put))
        if truth_put in ev:
            latencies.append(put - ev[truth_put])
    commands.sort()
    skipped = sum(b[0] - a[0] > 1e3 * SKIP_FACTOR * T_S for a, b in zip(commands, commands[1:], strict=False))
    latencies.sort()

    def pct(q: float) -> float:
        return (
            1e3 * latencies[min(len(latencies) - 1, int(q * len(latencies)))] if latencies else float("nan")
        )

    span_wall = commands[-1][1] - commands[0][1] if len(commands) > 1 else 0.0
    return {
        "commands": len(commands),
        "late": sum(lat > T_S for lat in latencies),
        "skipped": skipped,
        "latency_ms_p50": pct(0.5),
        "latency_ms_p99": pct(0.99),
        "latency_ms_max": 1e3 * latencies[-1] if latencies else float("nan"),
        "robot_time_rate": (commands[-1][0] - commands[0][0]) / 1e3 / span_wall
        if span_wall > 0
        else float("nan"),
    }


def _robot_of(process: str) -> str | None:
    return process.split(".", 1)[1] if "." in process else None


SHARED_SIMULATOR = "robot"  # the process name of the shared simulator (services.launcher.fleet_plan)


def egress_factor(topic: str) -> int:
    """Sessions of a fleet stack that subscribe to ``topic`` (each gets its own copy from the router)."""
    try:
        flow = CONTRACT[Topic(topic)]
    except ValueError:
        return 0
    running = {*STACK, "mission"}
    return len((flow.consumers - {"experiments"}) & running)


def run_size(spec: FleetSpec, n: int) -> dict[str, Any]:
    """One fleet of ``n`` robots for ``spec.seconds`` of wall time; the measurements of module docstring."""
    out = spec.out_dir / f"n{n}"
    out.mkdir(parents=True, exist_ok=True)
    for stale in [*out.glob("*.log"), *out.glob("mission.sqlite3*"), *out.glob("record/*/*")]:
        stale.unlink()
    # A previous run's supervisor latch (stopped mid-mission) would refuse this run's missions.
    shutil.rmtree(out / "state", ignore_errors=True)
    robots = [f"r{i}" for i in range(1, n + 1)]
    # Each robot's services record into their own folder (the files are named by service, not robot): the
    # supervisor's commands, and every service's put/receive times for the sensor-to-command latency.
    record_env = {
        f"{name}.{rid}": {
            "GOALREACH_RECORD_DIR": str(out / "record" / rid),
            "GOALREACH_RECORD_TOPICS": Topic.COMMAND.value,
            "GOALREACH_RECORD_TIMING": "true",
        }
        for rid in robots
        for name in STACK
    }
    if spec.shared_simulator:
        # The shared simulator records each robot into <dir>/<robot id>/, the folders above.
        record_env[SHARED_SIMULATOR] = {
            **record_env[f"robot.{robots[0]}"],
            "GOALREACH_RECORD_DIR": str(out / "record"),
        }
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    http_port = free_port()
    settings = Settings().with_updates(
        bus={"connect": [endpoint]},
        clock={"mode": "realtime", "speed": spec.speed},
        terrain=spec.terrain,
        seed=spec.seed,
        localization="standin",
        state_dir=str(out / "state"),
        log_level="WARNING",
    )
    extra = {
        "GOALREACH_API_TOKEN": TOKEN,
        "GOALREACH_HTTP_PORT": str(http_port),
        "GOALREACH_DB_PATH": str(out / "mission.sqlite3"),
    }
    if spec.control_nice is not None:
        extra[ENV_CONTROL_NICE] = str(spec.control_nice)
    group = ProcessGroup()
    observer = Observer()
    # What the rest of the machine uses with none of this stack running (it may be shared).
    busy_a, total_a = _cpu_times()
    time.sleep(3.0)
    busy_b, total_b = _cpu_times()
    others_busy = (busy_b - busy_a) / max(1, total_b - total_a)
    load_before = _loadavg()
    started = time.monotonic()
    seq = FIELD[spec.terrain]
    try:
        start_stack(
            settings,
            group,
            router_listen=endpoint,
            services=(*STACK, "mission"),
            extra_env=extra,
            log_dir=str(out),
            robots=robots,
            service_env=record_env,
            shared_simulator=spec.shared_simulator,
        )
        with (
            open_session(settings.bus) as session,
            httpx.Client(base_url=f"http://127.0.0.1:{http_port}", timeout=10.0) as client,
        ):
            bus = Bus(session, robots[0], "experiments")
            alive = AliveSet()
            bus.watch_alive(alive.update, robot_id="*")
            deadline = time.monotonic() + 60.0 + 10.0 * n
            while not all(set(STACK) | {"mission"} <= alive.services(r) for r in robots):
                exited = group.first_exited()
                if exited is not None:
                    raise FleetError(f"{exited[0]} exited with code {exited[1]} (logs in {out})")
                if time.monotonic() > deadline:
                    missing = {r: sorted(set(STACK) - alive.services(r)) for r in robots}
                    raise FleetError(f"services did not come up: {missing} (logs in {out})")
                time.sleep(0.2)
            up_s = time.monotonic() - started
            sub = session.declare_subscriber(f"goalreach/*/{Topic.TRANSITION.value}", observer.on_transition)
            body = {
                "name": f"fleet-{spec.terrain}",
                "goals": [{"x": x, "y": y} for x, y in seq.goals],
                "safe_site": {"x": seq.safe_site[0], "y": seq.safe_site[1]},
            }
            auth = {"Authorization": f"Bearer {TOKEN}"}
            missions: dict[str, str] = {}
            post_deadline = time.monotonic() + 30.0
            for rid in robots:
                while True:
                    try:
                        r = client.post(f"/api/v1/robots/{rid}/missions", json=body, headers=auth)
                    except httpx.HTTPError:
                        r = None
                    if r is not None and r.status_code == 201:
                        missions[rid] = r.json()["id"]
                        break
                    if time.monotonic() > post_deadline:
                        raise FleetError(
                            f"mission for {rid} refused: {r.text if r is not None else 'no answer'}"
                        )
                    time.sleep(0.5)
            time.sleep(spec.warmup_s)  # the planners' first answers to a new mission, not steady state
            logs = sorted(out.glob("*.log"))
            stale0 = _count_lines(logs, STALE_LINE)
            robot0 = robot_log_counts(logs)
            procs = {name: p.pid for name, p in group.procs}
            cpu0 = {name: _proc_cpu_s(pid) for name, pid in procs.items()}
            busy0, total0 = _cpu_times()
            observer.start()
            window0 = time.monotonic()
            while time.monotonic() - window0 < spec.seconds:
                exited = group.first_exited()
                if exited is not None:
                    raise FleetError(f"{exited[0]} exited with code {exited[1]} (logs in {out})")
                time.sleep(0.5)
            seen = observer.stop()
            window1 = time.monotonic()
            window_s = window1 - window0
            busy1, total1 = _cpu_times()
            cpu1 = {name: _proc_cpu_s(pid) for name, pid in procs.items()}
            stale1 = _count_lines(logs, STALE_LINE)
            robot1 = robot_log_counts(logs)
            traffic_s = 0.0
            if spec.traffic_s > 0:
                counter = session.declare_subscriber("goalreach/**", observer.on_sample)
                t0 = time.monotonic()
                time.sleep(spec.traffic_s)
                counter.undeclare()
                traffic_s = time.monotonic() - t0
            traffic = observer.take_traffic()
            reached = {}
            for rid, mid in missions.items():
                try:
                    m = client.get(f"/api/v1/robots/{rid}/missions/{mid}").json()
                    reached[rid] = int(m["goals_reached"])
                except (httpx.HTTPError, KeyError, ValueError):
                    reached[rid] = -1
            sub.undeclare()
            bus.close()
    except LaunchError as exc:
        raise FleetError(str(exc)) from exc
    finally:
        group.stop()  # SIGTERM: every recorder writes its timing file on close
    load_after = _loadavg()
    loops = {rid: loop_timing(out / "record" / rid, window0, window1) for rid in robots}
    zero = {"watchdog": 0, "resync": 0}
    robot_counts = {
        rid: {k: robot1.get(rid, zero)[k] - robot0.get(rid, zero)[k] for k in zero} for rid in robots
    }
    return _summarise(
        n,
        robots,
        seen,
        window_s,
        traffic=traffic,
        traffic_s=traffic_s,
        stale={k: stale1.get(k, 0) - v for k, v in stale0.items()},
        robot_counts=robot_counts,
        cpu={k: (cpu1[k] - cpu0[k]) / window_s for k in cpu0},
        machine_busy=(busy1 - busy0) / max(1, total1 - total0),
        reached=reached,
        loops=loops,
        extra={
            "shared_simulator": spec.shared_simulator,
            "machine_cpu_busy_before": others_busy,
            "load_before": load_before,
            "load_after": load_after,
            "startup_s": up_s,
            "goals": len(seq.goals),
            "out_dir": str(out),
        },
    )


def _summarise(
    n: int,
    robots: list[str],
    seen: dict[str, _RobotObs],
    window_s: float,
    *,
    traffic: dict[str, _RobotObs],
    traffic_s: float,
    stale: dict[str, int],
    robot_counts: dict[str, dict[str, int]],
    cpu: dict[str, float],
    machine_busy: float,
    reached: dict[str, int],
    loops: dict[str, dict[str, Any]],
    extra: dict[str, Any],
) -> dict[str, Any]:
    per_robot: dict[str, dict[str, Any]] = {}
    for rid in robots:
        obs = seen.get(rid, _RobotObs())
        loop = loops.get(rid, {})
        misses = {
            "late": int(loop.get("late", 0)),
            "skipped": int(loop.get("skipped", 0)),
            "stale": stale.get(f"actuator.{rid}", 0),
            "watchdog": robot_counts.get(rid, {}).get("watchdog", 0),
            "resync": robot_counts.get(rid, {}).get("resync", 0),
            "brakes": obs.brakes,
        }
        heard = traffic.get(rid, _RobotObs())
        per_robot[rid] = {
            **misses,
            "missed": sum(misses.values()),
            **{k: v for k, v in loop.items() if k not in misses},
            "goals_reached": reached.get(rid, -1),
            "messages_per_s": sum(heard.messages.values()) / traffic_s if traffic_s > 0 else float("nan"),
            "bytes_per_s": sum(heard.bytes.values()) / traffic_s if traffic_s > 0 else float("nan"),
        }
    topics = sorted({t for o in traffic.values() for t in o.messages})
    span = traffic_s if traffic_s > 0 else float("nan")
    per_topic = {
        t: {
            "messages_per_s_per_robot": sum(traffic[r].messages.get(t, 0) for r in robots if r in traffic)
            / span
            / n,
            "bytes_per_s_per_robot": sum(traffic[r].bytes.get(t, 0) for r in robots if r in traffic)
            / span
            / n,
            "subscribers": egress_factor(t),
        }
        for t in topics
    }
    msgs = statistics.fmean(p["messages_per_s"] for p in per_robot.values())
    byts = statistics.fmean(p["bytes_per_s"] for p in per_robot.values())
    cpu_by_service: dict[str, float] = defaultdict(float)
    for proc, cores in cpu.items():
        cpu_by_service[proc.split(".", 1)[0]] += cores
    stack_cores = sum(cpu.values())
    # A robot's services; the shared simulator (one process for all) shared out evenly.
    per_robot_cores = (
        sum(c for p, c in cpu.items() if _robot_of(p) is not None) + cpu.get(SHARED_SIMULATOR, 0.0)
    ) / n
    return {
        "robots": n,
        "window_s": window_s,
        "traffic_s": traffic_s,
        "ok": all(p["missed"] == 0 for p in per_robot.values()),
        "robots_missed": sum(p["missed"] > 0 for p in per_robot.values()),
        "missed_total": sum(p["missed"] for p in per_robot.values()),
        "robot_time_rate_min": min((p["robot_time_rate"] for p in per_robot.values()), default=float("nan")),
        "latency_ms_p99_max": max((p["latency_ms_p99"] for p in per_robot.values()), default=float("nan")),
        "messages_per_s_per_robot": msgs,
        "bytes_per_s_per_robot": byts,
        "router_egress_bytes_per_s_per_robot": sum(
            v["bytes_per_s_per_robot"] * v["subscribers"] for v in per_topic.values()
        ),
        "router_egress_messages_per_s_per_robot": sum(
            v["messages_per_s_per_robot"] * v["subscribers"] for v in per_topic.values()
        ),
        "machine_cpu_busy": machine_busy,
        "stack_cpu_cores": stack_cores,
        "cpu_cores_per_robot": per_robot_cores,
        "cpu_cores_by_service": dict(cpu_by_service),
        "per_topic": per_topic,
        "per_robot": per_robot,
        **extra,
    }


def run_fleet(spec: FleetSpec) -> dict[str, Any]:
    """Every size of ``spec.robots`` in turn; ``largest_ok`` is the largest N with no missed deadline."""
    spec.out_dir.mkdir(parents=True, exist_ok=True)
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per request would drown the progress
    cores = os.cpu_count() or 0
    runs = []
    for n in spec.robots:
        log.info("fleet of %d robots: %.0f s in real time at speed %g", n, spec.seconds, spec.speed)
        run = run_size(spec, n)
        log.info(
            "fleet of %d: %s, %d misses, load %.2f -> %.2f",
            n,
            "ok" if run["ok"] else "MISSED",
            run["missed_total"],
            run["load_before"],
            run["load_after"],
        )
        runs.append(run)
        time.sleep(3.0)  # let the machine settle between sizes
    ok = [r["robots"] for r in runs if r["ok"]]
    return {
        "cpu_count": cores,
        "speed": spec.speed,
        "seconds": spec.seconds,
        "terrain": spec.terrain,
        "localization": "standin",
        "control_nice": spec.control_nice,
        "shared_simulator": spec.shared_simulator,
        "largest_ok": max(ok) if ok else 0,
        "runs": runs,
    }


MISS_KINDS = ("late", "skipped", "stale", "watchdog", "resync", "brakes")


def table(result: dict[str, Any]) -> str:
    from services.cli import markdown_table

    rows = []
    for r in result["runs"]:
        misses = {k: sum(p[k] for p in r["per_robot"].values()) for k in MISS_KINDS}
        rows.append(
            [
                r["robots"],
                "yes" if r["ok"] else "no",
                f"{r['robots_missed']} of {r['robots']}",
                "/".join(str(misses[k]) for k in MISS_KINDS),
                r["missed_total"] / r["robots"] / (r["window_s"] / 60.0),
                r["latency_ms_p99_max"],
                r["robot_time_rate_min"],
                r["stack_cpu_cores"],
                r["cpu_cores_per_robot"],
                f"{100.0 * r['machine_cpu_busy_before']:.0f} / {100.0 * r['machine_cpu_busy']:.0f}",
                f"{r['load_before']:.2f} / {r['load_after']:.2f}",
                r["messages_per_s_per_robot"],
                r["bytes_per_s_per_robot"] / 1e3,
                r["router_egress_messages_per_s_per_robot"],
                r["router_egress_bytes_per_s_per_robot"] / 1e3,
            ]
        )
    head = [
        "N",
        "deadlines met",
        "robots that missed",
        "late/skipped/stale/watchdog/resync/brakes",
        "misses per robot-minute",
        "sensor-to-command p99 ms (worst robot)",
        "robot time rate (min)",
        "stack CPU (cores)",
        "cores per robot",
        "machine CPU % before / during",
        "load avg (1 min) before / after",
        "msg/s per robot into router",
        "kB/s per robot into router",
        "msg/s per robot out of router",
        "kB/s per robot out of router",
    ]
    text = markdown_table(head, rows)
    text += (
        f"\n\nLargest N with no missed deadline: {result['largest_ok']} "
        f"({result['cpu_count']} cores, speed {result['speed']}, {result['seconds']:.0f} s per size, "
        "stand-in localization"
        + (
            f", control processes at nice {result['control_nice']}"
            if result.get("control_nice") is not None
            else ""
        )
        + (", one shared robot simulator" if result.get("shared_simulator") else ", a robot process each")
        + ")"
    )
    return text


_IDS = re.compile(r"^\d+(,\d+)*$")


def parse_sizes(text: str) -> list[int]:
    """``"1,2,4,8,10"`` -> [1, 2, 4, 8, 10]."""
    if not _IDS.match(text.strip()):
        raise ValueError(f"--robots wants sizes such as 1,2,4,8,10, got {text!r}")
    sizes = [int(v) for v in text.split(",")]
    if any(not 1 <= v <= 64 for v in sizes):
        raise ValueError("fleet sizes must be between 1 and 64")
    return sizes
