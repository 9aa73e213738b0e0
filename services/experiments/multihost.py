"""``goalreach experiment multihost``: the secure deployment across four hosts, measured (issue 14, 3 and 4).

Hosts are Linux network namespaces (:mod:`services.experiments.netns`) in a star around the router's, so
every message between two hosts crosses the router and its links::

    robot computer  10.91.1.2  robot, actuator
    compute         10.91.2.2  localization (stand-in), planner, supervisor
    operator        10.91.3.2  mission service (HTTP on its 127.0.0.1), and this experiment's own session
    router          10.91.{1,2,3}.1  TLS only, mutual TLS, user/password, the contract's access control

Everything runs over what ``goalreach deploy init`` generates into a temporary folder (each process under
its own identity); only the ``tls`` part also runs a plain-tcp router for comparison. The experiment's own
session (identity ``experiments``) and HTTP client sit on the operator's host: the process moves its main
thread into that namespace (:func:`services.experiments.netns.entered`) before it opens anything.

Parts (each on a fresh set of processes in the same star; robot time at ``speed`` x wall time):

- ``mission``: the paper's asphalt sequence (``FIELD``, ``hold`` failure policy, no fault) through the HTTP
  API: completed, goals reached, each goal's error (the true position when the supervisor counts the goal
  done) and their RMSE, the API's own final errors, every transition to BRAKE, the pose-to-command delay as
  the observer sees it (p50 / p99), the actuator's stale-command episodes, and the bytes and packets per
  second the compute host sent and received (the kernel's counters of its veth link).
- ``tbf``: the same mission with the compute host's link capped by ``tbf`` at each of ``tbf_rates_bps``, on
  both ends of the veth pair (compute's egress and the router's egress towards it), applied once every
  service is up and before the mission is submitted; plus the qdiscs' counters (drops, overlimits).
- ``partition``: while the robot drives, the compute host's link is taken down (``ip link set down`` on the
  router's end; the veth peer loses carrier, nothing crosses either way), for ``partition_s`` of robot time,
  then up again. Measured in robot time from the partition: the actuator's stale-command brake (the only
  brake that can act: the supervisor is cut off), zero drive, the robot stopped and at rest, against
  T_lost and the paper's bounded deceleration; after the heal, the supervisor's first BRAKE and its latch,
  that the robot stays at rest until an operator acknowledges through the API, and that the mission
  resumes after it.
- ``partition_robot``: the same with the robot computer's link (robot and actuator): both talk through the
  router, so the cut separates them from each other as well as from the supervisor, and nothing but the
  robot's own command watchdog (``watchdog_s`` of robot time without an applied wheel command: drives to
  neutral, spring brakes on) can stop the drives. The observer hears nothing from that host meanwhile, so
  the stop is taken from the robot's own flight record (its truth and wheel states as it put them,
  ``GOALREACH_RECORD_DIR``): the watchdog's trip and the speed under 1 cm/s against
  :func:`watchdog_bound_s` and :func:`stop_bound_s`, the watchdog held until the heal; after the heal the
  same as ``partition`` (latched, at rest until the acknowledge, resumed after it), plus whether the
  actuator forgot what it had applied.
- ``restart``: while the robot drives, the router process is killed (SIGKILL) and started again with the
  same config after ``restart_down_s`` wall seconds. Measured: for each service, the wall time from the
  router listening again to its liveliness token reappearing (the experiment's own session reconnects every
  100 ms, so it hears them as they come; a token heard at the same moment as the session's own reconnection
  is an upper bound), whether any process exited instead, the robot's motion across the outage, the
  supervisor's latch, and that the mission resumes after an acknowledge.
- ``tls``: alternating rounds of a short drive (the first asphalt goal, ``tls_seconds`` of wall time) over a
  plain-tcp router (no TLS, no identities, no ACL) and over the secure one, same speed and seed: the
  pose-to-command latency from the services' own timing records (``GOALREACH_RECORD_TIMING``: the
  localization's put of a pose to the supervisor's put of the command of the same stamp, one monotonic
  clock for every namespace), and as the observer sees it.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import secrets
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import zenoh

from services.cliformat import finite
from services.deploy.init import Deployment, init, read_config
from services.experiments import netns
from services.experiments.chaos import (
    STOPPED_V_MPS,
    STOPPED_W_RADPS,
    Api,
    Observer,
    StopFigures,
    _wait_moving,
    acknowledge,
    after_heal,
    stop_figures,
)
from services.experiments.netns import Star
from services.experiments.sequences import FIELD
from services.experiments.timing import read_timing
from services.launcher import LaunchError, ProcessGroup, wait_port
from services.robot.dynamics import TURN_OMEGA_EPS_RADPS
from services.robot.model import TERRAIN_PARAMS, RobotParams, wheel_drives
from shared.bus import Bus, Received, read_record, zenoh_config
from shared.keys import Topic
from shared.messages import Command, Mode, Reason, SupervisorState, Truth, WheelCmd, WheelState
from shared.params import load_params
from shared.settings import BusSettings, Settings

log = logging.getLogger(__name__)

ROBOT_HOST, COMPUTE_HOST, OPERATOR_HOST = range(3)
HOSTS: dict[int, tuple[str, ...]] = {
    ROBOT_HOST: ("robot", "actuator"),
    COMPUTE_HOST: ("localization", "planner", "supervisor"),
    OPERATOR_HOST: ("mission",),
}
SERVICES = tuple(name for names in HOSTS.values() for name in names)
HOST_NAMES = {ROBOT_HOST: "robot computer", COMPUTE_HOST: "compute", OPERATOR_HOST: "operator"}
PORT = 7447
HTTP_PORT = 8080
ROBOT_ID = "r1"
PARTS = ("mission", "tbf", "partition", "partition_robot", "restart", "tls")
G_MPS2 = 9.81
# The experiment's own session retries a lost router this often (wall ms), so that it hears the services'
# tokens as they come back rather than after its own back-off.
OBSERVER_RETRY_MS = 100


class MultihostError(RuntimeError):
    """The hosts or the stack could not be set up (no namespaces, a service that never came up)."""


@dataclass
class MultihostSpec:
    parts: tuple[str, ...] = PARTS
    speed: float = 2.0
    seed: int = 0
    terrain: str = "asphalt"
    goals: int | None = None  # the first N goals of the sequence (None: all of them)
    out_dir: Path = Path("runs/multihost")
    tbf_rates_bps: tuple[float, ...] = (1e6, 2e5)
    tbf_burst_bytes: int = 4096
    tbf_latency_ms: float = 100.0
    partition_at_s: float = 8.0  # robot time (at least) of the partition / router kill, while driving
    partition_s: float = 6.0  # robot seconds the link stays down
    restart_down_s: float = 3.0  # wall seconds the router stays dead
    tls_rounds: int = 3  # rounds of (plain, secure), the order alternating per round
    tls_seconds: float = 20.0  # wall seconds of driving measured per run
    mission_timeout_s: float | None = None  # wall s (default: 420 robot s at the speed, plus 60)
    # "generated": the services' reconnection period as `deploy init` writes it; "default": Zenoh's own
    # (the identities' configs stripped of connect/retry), for comparison.
    zenoh_retry: str = "generated"

    def timeout_s(self) -> float:
        return self.mission_timeout_s or 420.0 / self.speed + 60.0


def stack_env(
    work: Path, *, speed: float, seed: int, terrain: str, token: str, log_level: str
) -> dict[str, str]:
    """The environment every process of the hosts shares (each service adds its endpoint and identity)."""
    settings = Settings().with_updates(
        clock={"mode": "realtime", "speed": speed},
        terrain=terrain,
        seed=seed,
        state_dir=str(work / "state"),
        log_level=log_level,
        localization="standin",
    )
    return {
        **os.environ,
        **settings.to_env(),
        "GOALREACH_HTTP_HOST": "127.0.0.1",
        "GOALREACH_HTTP_PORT": str(HTTP_PORT),
        "GOALREACH_API_TOKEN": token,
        "GOALREACH_DB_PATH": str(work / "mission.sqlite3"),
    }


class Hosts:
    """The router on the star's hub and every service on its host, each a process of one group.

    ``deployment``: the secure deployment (the router's generated config; each service connects over TLS
    with its own identity's client config); ``None``: a plain-tcp router and clients with no config file.
    Leaves beyond the three hosts (a test's intruder) are left alone.
    """

    def __init__(
        self, star: Star, deployment: Deployment | None, log_dir: Path | None, env: Mapping[str, str]
    ) -> None:
        self.star, self.deployment, self.log_dir, self.env = star, deployment, log_dir, dict(env)
        self.group = ProcessGroup()
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.service_env: dict[str, dict[str, str]] = {}  # added to one service's environment
        if log_dir is not None:
            log_dir.mkdir(parents=True, exist_ok=True)

    @property
    def secure(self) -> bool:
        return self.deployment is not None

    def endpoint(self, host: int) -> str:
        """Where a process on ``host`` dials the router."""
        return f"{'tls' if self.secure else 'tcp'}/{self.star.hub_address(host)}:{PORT}"

    def client_config(self, service: str) -> Path | None:
        if self.deployment is None:
            return None
        return self.deployment.client_config(
            service, None if service in ("mission", "experiments") else ROBOT_ID
        )

    def _log(self, name: str) -> str | None:
        return str(self.log_dir / f"{name}.log") if self.log_dir is not None else None

    def start_router(self) -> subprocess.Popen[bytes]:
        if self.deployment is not None:
            # The generated config listens on tls/0.0.0.0:7447 and on nothing else.
            args = ["--config", str(self.deployment.router_config())]
        else:
            args = ["--listen", f"tcp/0.0.0.0:{PORT}"]
        argv = netns.in_ns(
            self.star.hub, sys.executable, "-m", "services.router", *args, "--log-level", "WARNING"
        )
        proc = self.group.start("router", argv, self.env, self._log("router"))
        self.procs["router"] = proc
        return proc

    def kill_router(self) -> None:
        """SIGKILL the router (``ip netns exec`` execs it: the pid is the router's own)."""
        proc = self.procs["router"]
        proc.send_signal(signal.SIGKILL)
        proc.wait()

    def start_service(self, name: str) -> subprocess.Popen[bytes]:
        host = next(h for h, names in HOSTS.items() if name in names)
        own = {**self.env, **self.service_env.get(name, {}), "GOALREACH_ZENOH_CONNECT": self.endpoint(host)}
        config = self.client_config(name)
        if config is not None:
            own["GOALREACH_ZENOH_CONFIG"] = str(config)
        else:
            own.pop("GOALREACH_ZENOH_CONFIG", None)
        argv = netns.in_ns(self.star.leaves[host], sys.executable, "-m", f"services.{name}")
        proc = self.group.start(name, argv, own, self._log(name))
        self.procs[name] = proc
        return proc

    def start_services(self) -> None:
        for name in SERVICES:
            self.start_service(name)

    def exited(self) -> dict[str, int]:
        """Processes that have exited, with their return codes."""
        return {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}

    def observer_settings(self) -> BusSettings:
        """The experiment runner's session on the operator's host."""
        return BusSettings(
            config_file=self.client_config("experiments"),
            connect=[self.endpoint(OPERATOR_HOST)],
            connect_timeout_s=20.0,
        )

    def stop(self) -> None:
        self.group.stop()


@contextmanager
def observer_session(bus: BusSettings) -> Iterator[Any]:
    """A Zenoh session for ``bus`` that retries a lost router every OBSERVER_RETRY_MS."""
    conf = zenoh_config(bus)
    retry = {
        "period_init_ms": OBSERVER_RETRY_MS,
        "period_max_ms": OBSERVER_RETRY_MS,
        "period_increase_factor": 1,
    }
    conf.insert_json5("connect/retry", json.dumps(retry))
    session = zenoh.open(conf)
    try:
        yield session
    finally:
        session.close()


def loadavg() -> float:
    try:
        return float(Path("/proc/loadavg").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return math.nan


def _mission_body(spec: MultihostSpec, goals: list[tuple[float, float]], name: str) -> dict[str, Any]:
    seq = FIELD[spec.terrain]
    return {
        "goals": [{"x": x, "y": y} for x, y in goals],
        "safe_site": {"x": seq.safe_site[0], "y": seq.safe_site[1]},
        "on_failure": "hold",
        "name": name,
    }


def _goals(spec: MultihostSpec) -> list[tuple[float, float]]:
    seq = FIELD[spec.terrain].goals
    return list(seq if spec.goals is None else seq[: spec.goals])


class Run:
    """One set of processes on the hosts with the experiment's observer, for one measurement."""

    def __init__(self, star: Star, deployment: Deployment | None, spec: MultihostSpec, name: str) -> None:
        self.spec, self.name = spec, name
        self.dir = spec.out_dir / name
        self.dir.mkdir(parents=True, exist_ok=True)
        stale = [*self.dir.glob("*.log"), *self.dir.glob("*.tsv"), *self.dir.glob("*.jsonl")]
        for path in [*stale, *self.dir.glob("mission.sqlite3*"), *self.dir.glob("state/*/*")]:
            path.unlink()
        self.work = self.dir
        self.token = secrets.token_urlsafe(18)
        env = stack_env(
            self.work,
            speed=spec.speed,
            seed=spec.seed,
            terrain=spec.terrain,
            token=self.token,
            log_level="INFO",
        )
        self.hosts = Hosts(star, deployment, self.dir, env)
        self.api = Api(f"http://127.0.0.1:{HTTP_PORT}", self.token)
        self.tokens: list[tuple[float, str, bool]] = []  # (monotonic, service, alive) as heard
        self.heard: list[float] = []  # monotonic time of every truth heard (the session is up)
        self.last_heard: tuple[float, float] | None = None  # (monotonic, stamp) of the last truth heard
        self._lock = threading.Lock()

    def record_timing(self) -> None:
        """The services note when they put and receive each message (read back by :func:`read_timing`)."""
        self.hosts.env |= {
            "GOALREACH_RECORD_DIR": str(self.dir),
            "GOALREACH_RECORD_TIMING": "true",
            # The JSONL record itself only of a rare topic: the timing marks cover every topic anyway.
            "GOALREACH_RECORD_TOPICS": "goal_event",
        }

    def _on_alive(self, _robot: str, service: str, alive: bool) -> None:
        with self._lock:
            self.tokens.append((time.monotonic(), service, alive))

    def _on_truth(self, item: Received) -> None:
        now = time.monotonic()
        with self._lock:
            self.heard.append(now)
            if isinstance(item.msg, Truth):
                self.last_heard = (now, item.msg.stamp_s)

    @contextmanager
    def up(self) -> Iterator[tuple[Bus, Observer]]:
        """Router, observer session, services; every service alive. Everything stopped on exit."""
        try:
            self.hosts.start_router()
            wait_port(self.hosts.star.hub_address(OPERATOR_HOST), PORT, timeout_s=15.0)
            with observer_session(self.hosts.observer_settings()) as session:
                bus = Bus(session, ROBOT_ID, "experiments")
                obs = Observer(bus)
                bus.watch_alive(self._on_alive)
                bus.subscribe(Topic.TRUTH, self._on_truth)
                self.hosts.start_services()
                if not obs.alive.wait_for(ROBOT_ID, set(SERVICES), 90.0):
                    missing = set(SERVICES) - obs.alive.services(ROBOT_ID)
                    raise MultihostError(
                        f"services never came up across the hosts: {', '.join(sorted(missing))} "
                        f"(exited: {self.hosts.exited()}; logs in {self.dir})"
                    )
                try:
                    yield bus, obs
                finally:
                    bus.close()
        finally:
            self.hosts.stop()

    def submit(self, body: dict[str, Any], timeout_s: float = 60.0) -> str:
        deadline = time.monotonic() + timeout_s
        status = 0
        while time.monotonic() < deadline:
            status, answer = self.api.call("POST", "/api/v1/missions", body)
            if status == 201:
                return str(answer["id"])
            time.sleep(0.5)
        raise MultihostError(f"the mission service never accepted the mission (last status {status})")


class GoalTracker:
    """Each goal's error (the true position when the supervisor's goals_done count goes up, against the
    goal) and every transition of the supervisor to BRAKE (robot time, reason)."""

    def __init__(self, obs: Observer, goals: list[tuple[float, float]]) -> None:
        self.obs, self.goals = obs, goals
        self.lock = threading.Lock()
        self.errors: list[float] = []
        self.brakes: list[tuple[float, str]] = []
        self._done = 0
        self._mode: Mode | None = None

    def on(self, item: Received) -> None:
        msg = item.msg
        if not isinstance(msg, SupervisorState):
            return
        with self.lock:
            if msg.mode == Mode.BRAKE and self._mode not in (None, Mode.BRAKE):
                self.brakes.append((msg.stamp_s, str(msg.reason)))
            self._mode = msg.mode
            while msg.goals_done > self._done and self._done < len(self.goals):
                t = self.obs.last_truth()
                gx, gy = self.goals[self._done]
                self.errors.append(math.hypot(t.x_m - gx, t.y_m - gy) if t is not None else math.nan)
                self._done += 1


_STALE = re.compile(r"no fresh command at ([0-9.]+) s")


def stale_brakes(log_path: Path, t_from: float) -> list[float]:
    """Robot times of the actuator's stale-command brakes at or after ``t_from``, from its log: it warns
    once each time it goes from a fresh command to the bounded deceleration (README "Fail safe")."""
    try:
        text = log_path.read_text(errors="replace")
    except OSError:
        return []
    return sorted(t for t in (float(m.group(1)) for m in _STALE.finditer(text)) if t >= t_from)


def quantile_ms(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    ordered = sorted(values)
    return 1e3 * ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def _counters(star: Star) -> dict[str, int]:
    """The compute link's counters on the router's end: rx is what the compute host sent, tx what it got."""
    c = netns.link_counters(star.hub, star.hub_link(COMPUTE_HOST))
    return {**c, "t_ns": time.monotonic_ns()}


def _rates(before: dict[str, int], after: dict[str, int]) -> dict[str, float]:
    dt = (after["t_ns"] - before["t_ns"]) / 1e9
    if dt <= 0:
        return {}
    return {
        "compute_sends_kbit_s": 8e-3 * (after["rx_bytes"] - before["rx_bytes"]) / dt,
        "compute_receives_kbit_s": 8e-3 * (after["tx_bytes"] - before["tx_bytes"]) / dt,
        "compute_sends_packets_s": (after["rx_packets"] - before["rx_packets"]) / dt,
        "compute_receives_packets_s": (after["tx_packets"] - before["tx_packets"]) / dt,
        "seconds": dt,
    }


@dataclass
class MissionResult:
    link: str
    completed: bool = False
    goals: int = 0
    goals_done: int = 0
    goal_errors_m: list[float] = field(default_factory=list)  # true position when counted done
    goal_rmse_m: float = math.nan
    api_goal_states: list[str] = field(default_factory=list)
    api_goal_errors_m: list[float | None] = field(default_factory=list)  # the API's, where the robot rests
    brakes: list[str] = field(default_factory=list)
    robot_s: float = math.nan
    wall_s: float = math.nan
    pose_to_command_p50_ms: float = math.nan
    pose_to_command_p99_ms: float = math.nan
    pose_to_command_n: int = 0
    actuator_stale_episodes: int = 0  # from the submission on
    traffic: dict[str, float] = field(default_factory=dict)
    qdisc: dict[str, Any] = field(default_factory=dict)
    load_before: float = math.nan
    load_after: float = math.nan
    notes: list[str] = field(default_factory=list)


def run_mission(
    star: Star, dep: Deployment, spec: MultihostSpec, rate_bps: float | None = None
) -> MissionResult:
    """The mission across the hosts, with the compute link capped at ``rate_bps`` when given."""
    goals = _goals(spec)
    if rate_bps is None:
        link = "TLS, no cap"
        name = "mission"
    else:
        link = (
            f"TLS, tbf {rate_bps / 1e3:g} kbit/s both ways on the compute link "
            f"(burst {spec.tbf_burst_bytes} B, latency {spec.tbf_latency_ms:g} ms)"
        )
        name = f"tbf-{rate_bps / 1e3:g}k"
    res = MissionResult(link, goals=len(goals), load_before=loadavg())
    run = Run(star, dep, spec, name)
    t_submit = math.inf
    compute_links = (
        (star.hub, star.hub_link(COMPUTE_HOST)),
        (star.leaves[COMPUTE_HOST], star.leaf_link(COMPUTE_HOST)),
    )
    try:
        with run.up() as (bus, obs):
            track = GoalTracker(obs, goals)
            bus.subscribe(Topic.SUPERVISOR, track.on)
            if rate_bps is not None:
                for ns, dev in compute_links:
                    netns.tbf(ns, dev, rate_bps, spec.tbf_burst_bytes, spec.tbf_latency_ms)
                time.sleep(1.0)
            before = _counters(star)
            mission_id = run.submit(_mission_body(spec, goals, name))
            started = time.monotonic()
            first = obs.last_truth()
            t_submit = first.stamp_s if first is not None else 0.0
            with obs.lock:
                obs.delays_s.clear()
            log.info("%s: mission %s submitted at robot time %.2f s", name, mission_id, t_submit)

            def ended() -> bool:
                st = obs.state
                return st is not None and (
                    st.reason == Reason.MISSION_COMPLETE or (st.mode == Mode.BRAKE and st.latched)
                )

            obs.wait(ended, spec.timeout_s(), step_s=0.2)
            res.wall_s = time.monotonic() - started
            res.traffic = _rates(before, _counters(star))
            if rate_bps is not None:
                res.qdisc = {
                    "router_to_compute": netns.qdisc_counters(*compute_links[0]),
                    "compute_to_router": netns.qdisc_counters(*compute_links[1]),
                }
            st = obs.state
            if st is not None:
                res.completed = st.reason == Reason.MISSION_COMPLETE
                res.robot_s = st.stamp_s
                res.goals_done = st.goals_done
                if not res.completed:
                    res.notes.append(f"ended in {st.mode} ({st.reason}) at {st.stamp_s:.2f} s")
            with track.lock:
                res.brakes = [f"{t:.2f} s {r}" for t, r in track.brakes]
                res.goal_errors_m = list(track.errors)
            with obs.lock:
                delays = list(obs.delays_s)
            status, m = run.api.call("GET", f"/api/v1/missions/{mission_id}")
            if status == 200 and isinstance(m, dict):
                res.api_goal_states = [g["state"] for g in m.get("goals", [])]
                res.api_goal_errors_m = [g.get("error_m") for g in m.get("goals", [])]
        errs = [e for e in res.goal_errors_m if math.isfinite(e)]
        if errs:
            res.goal_rmse_m = math.sqrt(sum(e * e for e in errs) / len(errs))
        res.pose_to_command_p50_ms = quantile_ms(delays, 0.5)
        res.pose_to_command_p99_ms = quantile_ms(delays, 0.99)
        res.pose_to_command_n = len(delays)
    except (MultihostError, LaunchError, zenoh.ZError) as exc:
        res.notes.append(str(exc))
    finally:
        for ns, dev in compute_links:
            netns.clear_qdisc(ns, dev)
    res.actuator_stale_episodes = len(stale_brakes(run.dir / "actuator.log", t_submit))
    res.load_after = loadavg()
    return res


@dataclass
class PartitionResult:
    link: str
    partition_s: float = math.nan  # robot seconds the link was down
    t_partition_s: float = math.nan  # robot time of the partition
    v_partition_mps: float = math.nan
    omega_partition_radps: float = math.nan
    T_lost_s: float = math.nan
    actuator_brake_after_s: float = math.nan  # its first stale-command brake, robot s after the partition
    zero_drive_after_s: float = math.nan
    drive_zero_after_s: float = math.nan  # every desired wheel speed below 1 mm/s
    v_stopped_after_s: float = math.nan  # first true |v| < 1 cm/s
    v_stop_bound_s: float = math.nan  # T_lost + |v| / a_v^b
    stopped_after_s: float = math.nan  # first true |v| < 1 cm/s and |omega| < 0.01 rad/s
    stop_bound_s: float = math.nan  # T_lost + max(|v| / a_v^b, |omega| / a_omega^b)
    rest_after_s: float = math.nan
    distance_m: float = math.nan  # true path after the partition until the acknowledge
    v_at_heal_mps: float = math.nan
    trace: list[tuple[float, float, float, float]] = field(
        default_factory=list
    )  # (t - t0, v, omega, max v_d)
    supervisor_brake_after_s: float = math.nan  # stamp of its first BRAKE after the partition, minus t0
    supervisor_reason: str = ""
    supervisor_back_after_heal_s: float = math.nan  # robot s from the heal to its first state heard
    compute_tokens_left: list[str] = field(default_factory=list)  # tokens the observer saw leave meanwhile
    latched_after_heal: bool = False
    stayed_at_rest: bool = False  # from the heal to the acknowledge: |v| < 2 cm/s, |omega| never growing
    max_v_latched_mps: float = math.nan  # the largest |v| and |omega| from the heal to the acknowledge
    max_omega_latched_radps: float = math.nan
    # The supervisor's commands (robot s after the partition, v, omega, mode) from the heal to the
    # acknowledge: the first, and then one per robot second.
    commands_latched: list[tuple[float, float, float, str]] = field(default_factory=list)
    acknowledged: bool = False
    resumed: bool = False
    load_before: float = math.nan
    load_after: float = math.nan
    notes: list[str] = field(default_factory=list)


def run_partition(star: Star, dep: Deployment, spec: MultihostSpec) -> PartitionResult:
    """Take the compute host's link down while driving; brake, heal, latch, acknowledge, resume."""
    params = load_params("paper").supervisor
    res = PartitionResult(
        f"TLS; compute link down (ip link set {star.hub_link(COMPUTE_HOST)} down) "
        f"for {spec.partition_s:g} robot s",
        partition_s=spec.partition_s,
        T_lost_s=params.T_lost_s,
        load_before=loadavg(),
    )
    run = Run(star, dep, spec, "partition")
    wall_per_robot_s = 1.0 / spec.speed
    hub_if = star.hub_link(COMPUTE_HOST)
    link_down = False
    try:
        with run.up() as (bus, obs):
            sup_states: list[SupervisorState] = []
            drive: list[tuple[float, float]] = []  # (stamp, max |v_d|) of each wheel command
            lock = threading.Lock()

            def on_sup(item: Received) -> None:
                if isinstance(item.msg, SupervisorState):
                    with lock:
                        sup_states.append(item.msg)

            def on_cmd(item: Received) -> None:
                tel = item.msg.telemetry if isinstance(item.msg, WheelCmd) else None
                if tel is not None:
                    with lock:
                        drive.append((item.msg.stamp_s, max(abs(v) for v in tel.v_d_mps)))

            commands: list[tuple[float, float, float, str]] = []  # the supervisor's (stamp, v, omega, mode)

            def on_command(item: Received) -> None:
                if isinstance(item.msg, Command):
                    with lock:
                        commands.append(
                            (item.msg.stamp_s, item.msg.v_mps, item.msg.omega_radps, str(item.msg.mode))
                        )

            bus.subscribe(Topic.SUPERVISOR, on_sup)
            bus.subscribe(Topic.WHEEL_CMD, on_cmd)
            bus.subscribe(Topic.COMMAND, on_command)
            mission_id = run.submit(_mission_body(spec, _goals(spec), "partition"))
            at = _wait_moving(obs, spec.partition_at_s, 60.0 * wall_per_robot_s + 60.0)
            if at is None:
                raise MultihostError("the robot never drove")
            netns.set_link(star.hub, hub_if, up=False)
            link_down = True
            w_down = time.monotonic()
            t0 = at.stamp_s
            res.t_partition_s, res.v_partition_mps, res.omega_partition_radps = t0, at.v_mps, at.omega_radps
            log.info("partition: link down at robot time %.2f s, %.3f m/s", t0, at.v_mps)

            def robot_time() -> float:
                t = obs.last_truth()
                return t.stamp_s if t is not None else t0

            obs.wait(
                lambda: robot_time() >= t0 + spec.partition_s, spec.partition_s * wall_per_robot_s + 30.0
            )
            t = obs.last_truth()
            res.v_at_heal_mps = t.v_mps if t is not None else math.nan
            omega_heal = abs(t.omega_radps) if t is not None else 0.0
            netns.set_link(star.hub, hub_if, up=True)
            link_down = False
            t_heal = robot_time()
            log.info("partition: link up at robot time %.2f s", t_heal)
            with run._lock:
                res.compute_tokens_left = sorted(
                    {s for w, s, alive in run.tokens if w >= w_down and not alive}
                )
            after_heal(
                obs,
                t0=t0,
                t_heal=t_heal,
                omega_heal=omega_heal,
                sup_states=sup_states,
                drive=drive,
                lock=lock,
                wall_per_robot_s=wall_per_robot_s,
                latch_timeout_s=30.0,
                commands=commands,
            ).copy_into(res)
            res.v_stop_bound_s = params.T_lost_s + abs(at.v_mps) / params.a_v_b_mps2
            res.stop_bound_s = params.T_lost_s + max(
                abs(at.v_mps) / params.a_v_b_mps2, abs(at.omega_radps) / params.a_omega_b_radps2
            )
            res.acknowledged = acknowledge(run.api, mission_id)
            res.resumed = _resumed(obs)
    except (MultihostError, LaunchError, zenoh.ZError) as exc:
        res.notes.append(str(exc))
    finally:
        if link_down:
            netns.set_link(star.hub, hub_if, up=True)
    if math.isfinite(res.t_partition_s):
        stale = stale_brakes(run.dir / "actuator.log", res.t_partition_s)
        res.actuator_brake_after_s = stale[0] - res.t_partition_s if stale else math.nan
    res.load_after = loadavg()
    return res


def _resumed(obs: Observer, timeout_s: float = 40.0) -> bool:
    """Whether the supervisor runs again and the robot moves, on a state and a truth newer than the ones
    heard when called (an observer that hears nothing any more must not count its last ones)."""
    with obs.lock:
        t_from = obs.truth[-1].stamp_s if obs.truth else -math.inf
        s_from = obs.state.stamp_s if obs.state is not None else -math.inf

    def going() -> bool:
        s, t = obs.state, obs.last_truth()
        return (
            s is not None
            and s.stamp_s > s_from
            and s.mode in (Mode.RUN, Mode.WARNING)
            and t is not None
            and t.stamp_s > t_from
            and abs(t.v_mps) > 0.05
        )

    return obs.wait(going, timeout_s)


@dataclass
class RobotPartitionResult(PartitionResult):
    """A partition of the robot computer. The stop is taken from the robot's own flight record (its truth
    and wheel states as it put them: the observer hears nothing from that host while it is cut off);
    ``t_partition_s`` is the robot time of the cut (the last truth heard before it, advanced by the wall
    time until ``ip link set down`` was called); ``v_stop_bound_s`` is :func:`watchdog_bound_s` plus
    :func:`stop_bound_s`, not T_lost's. The actuator's stale brake and its "applied command forgotten" are
    stamped with the wheel states it answers: it gets the queued ones after the heal."""

    t_last_heard_s: float = math.nan  # stamp of the last truth the observer heard before the cut
    cut_window_s: float = math.nan  # robot s the `ip link set down` took (the cut is somewhere in it)
    watchdog_s: float = math.nan  # the robot's command watchdog (robot s without an applied command)
    watchdog_after_s: float = math.nan  # its first wheel state with the watchdog tripped, robot s after
    watchdog_bound_s: float = math.nan  # watchdog_s + 2 control ticks
    watchdog_held: bool = False  # every wheel state from the trip to the heal says tripped
    rim_at_trip_mps: list[float] = field(default_factory=list)  # the last wheel state before the trip
    # The largest |v| and |omega| from the rest (rest_after_s) to the heal (the record).
    max_v_partitioned_mps: float = math.nan
    max_omega_partitioned_radps: float = math.nan
    t_heal_s: float = math.nan  # robot time of the heal (the cut + speed x the wall time it lasted)
    record_truth_n: int = 0  # truths in the robot's record after the cut (20 Hz of robot time)
    observer_truth_in_partition: int = 0  # truths stamped inside the partition the observer heard later
    actuator_forgot_after_s: float = math.nan  # "the robot's watchdog stopped the drives": applied forgotten


def watchdog_bound_s() -> float:
    """Robot s from the cut of the robot computer's link to the robot's watchdog tripping, at most.

    The watchdog trips ``watchdog_s`` after the last applied wheel command. The cut stops them; one already
    delivered may still be applied one control tick later, and the cut's robot time is estimated from the
    last truth heard (its latency, about a tick, not counted): ``watchdog_s + 2 control_dt`` (plus the time
    ``ip link set down`` took, added by the caller)."""
    robot = RobotParams()
    return robot.watchdog_s + 2.0 * robot.control_dt_s


def _flow_end_s(rim_mps: list[float]) -> float:
    """Robot s from the drives' neutral (u = 0) to the last pump flow, at most (:func:`stop_bound_s`)."""
    robot = RobotParams()
    drives = wheel_drives(robot)
    noise = 3.0 * robot.sensors.wheel_speed_noise_mps
    flow_end = 0.0
    for i, rim in enumerate(rim_mps):
        db, n = float(drives.deadband[i]), float(drives.metering_exponent[i])
        v_top = float(drives.q_max_m3ps[i]) * robot.body.wheel_radius_m / robot.drive.k_m_m3_per_rad
        x0 = db + (1.0 - db) * min(1.0, (abs(rim) + noise) / v_top) ** (1.0 / n)
        flow_end = max(flow_end, float(drives.lag_s[i]) * math.log(x0 / db))
    return flow_end


def stop_bound_s(rim_mps: list[float], v_mps: float, terrain: str) -> float:
    """Robot s from the watchdog's trip to the speed under 1 cm/s, at most, for the drives' rim speeds
    ``rim_mps`` (the last wheel state before the trip) and the body speed ``v_mps`` (the largest up to it).

    The trip puts the drives to neutral (u = 0) and the spring brakes on, but each valve spool follows u
    with its first-order lag: x(t) = x0 exp(-t / lag), and the pump's flow stops only when |x| falls below
    the deadband, lag ln(x0 / deadband) later. x0 is the opening that gives the wheel's rim speed, from the
    flow law (rim speed = v_top ((|x| - deadband) / (1 - deadband))^n, this machine's own constants per
    wheel, the rim speed taken 3 sigma of sensor noise high). Once no flow drives them the brakes (9 kN m per
    wheel, above what traction can take) stop the wheels and the ground decelerates the body by at least
    mu_peak g tanh(0.01 / v_slip) down to 1 cm/s (rolling resistance only helps). Plus one frame period: the
    truth is sampled at 20 Hz."""
    robot = RobotParams()
    ground = TERRAIN_PARAMS[terrain]
    decel = ground.traction_peak * G_MPS2 * math.tanh(STOPPED_V_MPS / ground.slip_speed_mps)
    return _flow_end_s(rim_mps) + max(0.0, abs(v_mps) - STOPPED_V_MPS) / decel + robot.frame_period_s


def yaw_stop_bound_s(rim_mps: list[float], omega_radps: float, terrain: str) -> float:
    """Robot s from the watchdog's trip to the yaw rate under 0.01 rad/s, at most, for the rim speeds
    ``rim_mps`` at the trip and the yaw rate ``omega_radps`` (the largest up to it).

    After the last pump flow (:func:`stop_bound_s`) nothing drives a turn, and the body's yaw decelerates by
    at least the skid-steer turning resistance alone, mu_lat m g L / 2 tanh(omega / omega_eps) / I_z
    (services/robot/dynamics.py), taken at the threshold 0.01 rad/s where it is smallest. The braked
    wheels' traction also opposes the turn, but while the body still slides forward their slip saturates
    and that moment can vanish, so it is not counted. Plus one frame period (20 Hz truth)."""
    robot = RobotParams()
    ground = TERRAIN_PARAMS[terrain]
    body = robot.body
    turn_nm = ground.lateral_friction * body.mass_kg * G_MPS2 * body.wheelbase_m / 2.0
    alpha = turn_nm * math.tanh(STOPPED_W_RADPS / TURN_OMEGA_EPS_RADPS) / body.yaw_inertia_kgm2
    return _flow_end_s(rim_mps) + max(0.0, abs(omega_radps) - STOPPED_W_RADPS) / alpha + robot.frame_period_s


_FORGOT = re.compile(r"the robot's watchdog stopped the drives at ([0-9.]+) s")


def _robot_record(path: Path) -> tuple[list[Truth], list[WheelState]]:
    truth: list[Truth] = []
    states: list[WheelState] = []
    try:
        for _topic, msg in read_record(path):
            if isinstance(msg, Truth):
                truth.append(msg)
            elif isinstance(msg, WheelState):
                states.append(msg)
    except OSError:
        pass
    return truth, states


def run_partition_robot(star: Star, dep: Deployment, spec: MultihostSpec) -> RobotPartitionResult:
    """Take the robot computer's link down while driving: robot and actuator lose each other (both talk
    through the router), the supervisor loses the robot's clock and poses. The robot's own command watchdog
    must stop the drives; after the heal the supervisor must be latched, the robot at rest until the
    acknowledge, and the mission must resume after it."""
    params = load_params("paper").supervisor
    robot = RobotParams()
    res = RobotPartitionResult(
        f"TLS; robot computer's link down (ip link set {star.hub_link(ROBOT_HOST)} down) "
        f"for {spec.partition_s:g} robot s",
        partition_s=spec.partition_s,
        T_lost_s=params.T_lost_s,
        watchdog_s=robot.watchdog_s,
        load_before=loadavg(),
    )
    run = Run(star, dep, spec, "partition_robot")
    # The robot records what it puts (the observer hears nothing from its host while it is cut off).
    run.hosts.service_env["robot"] = {
        "GOALREACH_RECORD_DIR": str(run.dir),
        "GOALREACH_RECORD_TOPICS": "truth,wheel_state",
        "GOALREACH_RECORD_TIMING": "false",
    }
    wall_per_robot_s = 1.0 / spec.speed
    hub_if = star.hub_link(ROBOT_HOST)
    link_down = False
    t0 = math.nan
    try:
        with run.up() as (bus, obs):
            sup_states: list[SupervisorState] = []
            lock = threading.Lock()

            def on_sup(item: Received) -> None:
                if isinstance(item.msg, SupervisorState):
                    with lock:
                        sup_states.append(item.msg)

            commands: list[tuple[float, float, float, str]] = []  # the supervisor's (stamp, v, omega, mode)

            def on_command(item: Received) -> None:
                if isinstance(item.msg, Command):
                    with lock:
                        commands.append(
                            (item.msg.stamp_s, item.msg.v_mps, item.msg.omega_radps, str(item.msg.mode))
                        )

            bus.subscribe(Topic.SUPERVISOR, on_sup)
            bus.subscribe(Topic.COMMAND, on_command)
            mission_id = run.submit(_mission_body(spec, _goals(spec), "partition_robot"))
            at = _wait_moving(obs, spec.partition_at_s, 60.0 * wall_per_robot_s + 60.0)
            if at is None:
                raise MultihostError("the robot never drove")
            w_before = time.monotonic()
            netns.set_link(star.hub, hub_if, up=False)
            link_down = True
            w_down = time.monotonic()
            with run._lock:
                w_heard, t_heard = run.last_heard or (w_before, at.stamp_s)
            # The cut happened between w_before and w_down: in robot time from t0 (the last truth heard,
            # advanced to w_before) to t0 + cut_window_s (advanced to w_down). Figures count from t0; the
            # bounds add the window.
            t0 = t_heard + spec.speed * max(0.0, w_before - w_heard)
            res.cut_window_s = spec.speed * (w_down - w_before)
            res.t_last_heard_s = t_heard
            res.t_partition_s, res.v_partition_mps, res.omega_partition_radps = t0, at.v_mps, at.omega_radps
            res.watchdog_bound_s = watchdog_bound_s() + res.cut_window_s
            log.info("partition_robot: link down at robot time %.2f s, %.3f m/s", t0, at.v_mps)
            time.sleep(spec.partition_s * wall_per_robot_s)
            netns.set_link(star.hub, hub_if, up=True)
            link_down = False
            w_up = time.monotonic()
            t_heal = t0 + spec.speed * (w_up - w_down)
            res.t_heal_s = t_heal
            log.info("partition_robot: link up at robot time %.2f s", t_heal)
            with run._lock:
                res.compute_tokens_left = sorted(
                    {s for w, s, alive in run.tokens if w >= w_down and not alive}
                )
            # The robot should have stopped long before the heal: from the heal on its yaw rate stays under
            # 0.01 rad/s (the observer cannot know the heal's value).
            heal = after_heal(
                obs,
                t0=t0,
                t_heal=t_heal,
                omega_heal=0.0,
                sup_states=sup_states,
                drive=[],
                lock=lock,
                wall_per_robot_s=wall_per_robot_s,
                latch_timeout_s=30.0,
                commands=commands,
            )
            heal.copy_into(res)
            with obs.lock:
                res.observer_truth_in_partition = sum(1 for m in obs.truth if t0 < m.stamp_s < t_heal)
                heard_after = any(m.stamp_s >= t_heal for m in obs.truth)
            if not heard_after:
                res.notes.append("the observer heard no truth after the heal")
            res.acknowledged = acknowledge(run.api, mission_id)
            res.resumed = _resumed(obs)
    except (MultihostError, LaunchError, zenoh.ZError) as exc:
        res.notes.append(str(exc))
    finally:
        if link_down:
            netns.set_link(star.hub, hub_if, up=True)
    # The record is complete once the robot has stopped (run.up's exit).
    if math.isfinite(t0):
        truth, states = _robot_record(run.dir / "robot.jsonl")
        res.record_truth_n = sum(1 for m in truth if m.stamp_s >= t0)
        if not truth:
            res.notes.append("no flight record of the robot")
        tripped = [w.stamp_s for w in states if w.stamp_s >= t0 and w.watchdog_tripped]
        stop = stop_figures(truth, t0, [], tripped)
        for f in fields(StopFigures):
            setattr(res, f.name, getattr(stop, f.name))
        res.stop_bound_s = math.nan  # set below from the trip: watchdog + the slower of speed and yaw
        if tripped:
            t_trip = tripped[0]
            res.watchdog_after_s = t_trip - t0
            t_heal = res.t_heal_s if math.isfinite(res.t_heal_s) else math.inf
            held = [w for w in states if t_trip <= w.stamp_s < t_heal]
            res.watchdog_held = bool(held) and all(w.watchdog_tripped for w in held)
            before = [w for w in states if w.stamp_s < t_trip]
            up_to = [m for m in truth if t0 - 0.1 <= m.stamp_s <= t_trip + 0.05]
            if before and up_to:
                rim = list(before[-1].wheel_speed_mps)
                res.rim_at_trip_mps = [round(v, 4) for v in rim]
                res.v_stop_bound_s = res.watchdog_bound_s + stop_bound_s(
                    rim, max(abs(m.v_mps) for m in up_to), spec.terrain
                )
                res.stop_bound_s = max(
                    res.v_stop_bound_s,
                    res.watchdog_bound_s
                    + yaw_stop_bound_s(rim, max(abs(m.omega_radps) for m in up_to), spec.terrain),
                )
            if math.isfinite(res.rest_after_s):
                still = [m for m in truth if t0 + res.rest_after_s <= m.stamp_s < t_heal]
                if still:
                    res.max_v_partitioned_mps = max(abs(m.v_mps) for m in still)
                    res.max_omega_partitioned_radps = max(abs(m.omega_radps) for m in still)
        try:
            text = (run.dir / "actuator.log").read_text(errors="replace")
        except OSError:
            text = ""
        forgot = [float(m.group(1)) for m in _FORGOT.finditer(text)]
        forgot = [t for t in forgot if t >= t0]
        res.actuator_forgot_after_s = forgot[0] - t0 if forgot else math.nan
        stale = stale_brakes(run.dir / "actuator.log", t0)
        res.actuator_brake_after_s = stale[0] - t0 if stale else math.nan
    res.load_after = loadavg()
    return res


@dataclass
class RestartResult:
    link: str
    down_wall_s: float = math.nan  # from the kill to the new router listening
    t_kill_s: float = math.nan  # robot time of the last truth heard before the kill
    v_kill_mps: float = math.nan
    reconnect_after_s: dict[str, float] = field(default_factory=dict)  # wall s from listening to its token
    observer_after_s: float = math.nan  # wall s from listening to the observer's first truth
    not_back: list[str] = field(default_factory=list)
    exited: dict[str, int] = field(default_factory=dict)  # processes that exited instead of reconnecting
    robot_s_across: float = math.nan  # robot time that passed between the last truth before and first after
    displacement_m: float = math.nan  # true displacement across the outage
    goal_m: float = math.nan  # v^2 / (2 a_v^b) + v T_s: what a stop within the bounds would travel
    v_after_mps: float = math.nan  # the first truth heard after the restart
    watchdog_seen: bool = False  # wheel states after the outage say the robot's watchdog had tripped
    supervisor_reason: str = ""
    latched: bool = False
    stayed_at_rest: bool = False  # |v| < 2 cm/s from the latch for 4 robot s, until the acknowledge
    max_v_latched_mps: float = math.nan
    max_omega_latched_radps: float = math.nan
    # (robot s after the kill, v, omega) of the truth heard after the outage: the first, then one per second.
    trace: list[tuple[float, float, float]] = field(default_factory=list)
    acknowledged: bool = False
    resumed: bool = False
    load_before: float = math.nan
    load_after: float = math.nan
    notes: list[str] = field(default_factory=list)


def run_restart(star: Star, dep: Deployment, spec: MultihostSpec) -> RestartResult:
    """Kill the router while driving, start it again with the same config: who reconnects, how fast."""
    params = load_params("paper").supervisor
    res = RestartResult(
        f"TLS; router SIGKILLed, restarted with the same config after {spec.restart_down_s:g} wall s",
        load_before=loadavg(),
    )
    run = Run(star, dep, spec, "restart")
    wall_per_robot_s = 1.0 / spec.speed
    try:
        with run.up() as (_bus, obs):
            mission_id = run.submit(_mission_body(spec, _goals(spec), "restart"))
            at = _wait_moving(obs, spec.partition_at_s, 60.0 * wall_per_robot_s + 60.0)
            if at is None:
                raise MultihostError("the robot never drove")
            w_kill = time.monotonic()
            run.hosts.kill_router()
            res.t_kill_s, res.v_kill_mps = at.stamp_s, at.v_mps
            res.goal_m = at.v_mps**2 / (2 * params.a_v_b_mps2) + abs(at.v_mps) * params.T_s
            log.info("restart: router killed at robot time %.2f s, %.3f m/s", at.stamp_s, at.v_mps)
            time.sleep(spec.restart_down_s)
            run.hosts.start_router()
            wait_port(star.hub_address(OPERATOR_HOST), PORT, timeout_s=15.0)
            w_up = time.monotonic()
            res.down_wall_s = w_up - w_kill
            services = set(SERVICES)

            def back() -> set[str]:
                with run._lock:
                    return {s for w, s, alive in run.tokens if w > w_kill and alive} & services

            obs.wait(lambda: back() == services or bool(run.hosts.exited()), 60.0, step_s=0.02)
            with run._lock:
                for w, s, alive in run.tokens:
                    if w > w_kill and alive and s in services:
                        res.reconnect_after_s.setdefault(s, w - w_up)
                heard = [w for w in run.heard if w >= w_up]
            res.observer_after_s = heard[0] - w_up if heard else math.nan
            res.not_back = sorted(services - set(res.reconnect_after_s))
            res.exited = run.hosts.exited()
            with obs.lock:
                after = [m for m in obs.truth if m.stamp_s > at.stamp_s + 0.5]
                res.watchdog_seen = any(s > at.stamp_s for s in obs.zero_drive_s)
            if after:
                first = after[0]
                res.robot_s_across = first.stamp_s - at.stamp_s
                res.displacement_m = math.hypot(first.x_m - at.x_m, first.y_m - at.y_m)
                res.v_after_mps = first.v_mps
            obs.wait(lambda: obs.state is not None and obs.state.latched, 30.0)
            st = obs.state
            if st is not None:
                res.supervisor_reason, res.latched = str(st.reason), st.latched
            t_latched = obs.last_truth()
            hold_from = t_latched.stamp_s if t_latched is not None else 0.0
            obs.wait(
                lambda: (t := obs.last_truth()) is not None and t.stamp_s >= hold_from + 4.0,
                4.0 * wall_per_robot_s + 10.0,
            )
            with obs.lock:
                held = [m for m in obs.truth if m.stamp_s >= hold_from]
            res.stayed_at_rest = bool(held) and all(abs(m.v_mps) < 0.02 for m in held)
            if held:
                res.max_v_latched_mps = max(abs(m.v_mps) for m in held)
                res.max_omega_latched_radps = max(abs(m.omega_radps) for m in held)
            with obs.lock:
                heard_after = [m for m in obs.truth if m.stamp_s > at.stamp_s + 0.5]
            next_t = -math.inf
            for m in heard_after:
                if m.stamp_s >= next_t:
                    res.trace.append(
                        (round(m.stamp_s - at.stamp_s, 2), round(m.v_mps, 4), round(m.omega_radps, 4))
                    )
                    next_t = m.stamp_s + 1.0
            if res.latched:
                res.acknowledged = acknowledge(run.api, mission_id)
            res.resumed = _resumed(obs)
    except (MultihostError, LaunchError, zenoh.ZError) as exc:
        res.notes.append(str(exc))
    res.load_after = loadavg()
    return res


@dataclass
class TlsRun:
    mode: str  # plain or secure
    round: int
    p50_ms: float = math.nan  # pose put -> command put, the services' timing records
    p99_ms: float = math.nan
    n: int = 0
    observer_p50_ms: float = math.nan  # pose heard -> command heard by the observer
    observer_p99_ms: float = math.nan
    brakes: int = 0
    load_before: float = math.nan
    load_after: float = math.nan
    notes: list[str] = field(default_factory=list)


def _pose_to_command_s(directory: Path, t_from: float) -> list[float]:
    """For each stamp from ``t_from`` on: the supervisor's command put minus the localization's pose put."""
    pose = ("localization", "put", "pose")
    command = ("supervisor", "put", "command")
    out = []
    for stamp_ms, events in read_timing(directory).items():
        if stamp_ms >= 1e3 * t_from and pose in events and command in events:
            out.append(events[command] - events[pose])
    return out


def run_tls_round(star: Star, dep: Deployment | None, spec: MultihostSpec, rnd: int) -> TlsRun:
    mode = "secure" if dep is not None else "plain"
    res = TlsRun(mode, rnd, load_before=loadavg())
    run = Run(star, dep, spec, f"tls-{rnd}-{mode}")
    run.record_timing()
    t_submit = math.inf
    delays: list[float] = []
    try:
        with run.up() as (_bus, obs):
            run.submit(_mission_body(spec, _goals(spec)[:1], f"tls-{mode}"))
            first = obs.last_truth()
            t_submit = first.stamp_s if first is not None else 0.0
            with obs.lock:
                obs.delays_s.clear()
                brakes0 = obs.transitions_to_brake
            time.sleep(spec.tls_seconds)
            with obs.lock:
                delays = list(obs.delays_s)
                res.brakes = obs.transitions_to_brake - brakes0
    except (MultihostError, LaunchError, zenoh.ZError) as exc:
        res.notes.append(str(exc))
    # The timing records are written when the services stop (run.up's exit).
    timed = _pose_to_command_s(run.dir, t_submit)
    res.p50_ms, res.p99_ms, res.n = quantile_ms(timed, 0.5), quantile_ms(timed, 0.99), len(timed)
    res.observer_p50_ms, res.observer_p99_ms = quantile_ms(delays, 0.5), quantile_ms(delays, 0.99)
    res.load_after = loadavg()
    return res


def run_tls(star: Star, dep: Deployment, spec: MultihostSpec) -> dict[str, Any]:
    runs: list[TlsRun] = []
    for rnd in range(spec.tls_rounds):
        order: list[Deployment | None] = [None, dep] if rnd % 2 == 0 else [dep, None]
        for d in order:
            log.info("tls: round %d, %s", rnd, "secure" if d is not None else "plain")
            runs.append(run_tls_round(star, d, spec, rnd))
    summary: dict[str, Any] = {}
    for mode in ("plain", "secure"):
        mine = [r for r in runs if r.mode == mode]
        p50s = [r.p50_ms for r in mine if math.isfinite(r.p50_ms)]
        p99s = [r.p99_ms for r in mine if math.isfinite(r.p99_ms)]
        summary[mode] = {
            "median_of_p50_ms": statistics.median(p50s) if p50s else math.nan,
            "median_of_p99_ms": statistics.median(p99s) if p99s else math.nan,
            "samples": sum(r.n for r in mine),
        }
    return {"runs": [asdict(r) for r in runs], "summary": summary}


def _strip_retry(dep: Deployment) -> None:
    """Every identity's client config without ``connect/retry``: Zenoh's default reconnection period."""
    for path in (dep.directory / "identities").glob("*/zenoh.json5"):
        conf = read_config(path)
        conf.pop("connect", None)
        path.write_text(json.dumps(conf, indent=2) + "\n")


def _retry_of(dep: Deployment) -> Any:
    """The reconnection period the services run with (None: Zenoh's default, 1 s doubling to 4 s)."""
    return read_config(dep.client_config("supervisor", ROBOT_ID)).get("connect", {}).get("retry")


def _interrupt(_signum: int, _frame: Any) -> None:
    raise KeyboardInterrupt


def run_multihost(spec: MultihostSpec, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Every part of ``spec.parts`` in one four-host star (three hosts and the router's)."""
    say = progress or log.info
    if threading.current_thread() is threading.main_thread():
        # A SIGTERM unwinds like Ctrl-C, so that the namespaces, qdiscs and processes are cleaned up.
        signal.signal(signal.SIGTERM, _interrupt)
    reason = netns.why_no_netns()
    if reason:
        raise MultihostError(f"cannot run the hosts: {reason}")
    if spec.zenoh_retry not in ("generated", "default"):
        raise MultihostError(f"zenoh_retry must be generated or default, not {spec.zenoh_retry!r}")
    unknown = sorted(set(spec.parts) - set(PARTS))
    if unknown:
        raise MultihostError(f"unknown parts {', '.join(unknown)} (known: {', '.join(PARTS)})")
    spec.out_dir.mkdir(parents=True, exist_ok=True)
    out: dict[str, Any] = {
        "speed": spec.speed,
        "seed": spec.seed,
        "terrain": spec.terrain,
        "localization": "standin",
        "planner": Settings().planner,
        "profile": "paper",
        "started_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        "load_before": loadavg(),
    }
    with tempfile.TemporaryDirectory(prefix="gr-multihost-") as tmp, netns.star(3) as star:
        dep = init(Path(tmp) / "deploy", [ROBOT_ID], [star.hub_address(i) for i in range(3)])
        if spec.zenoh_retry == "default":
            _strip_retry(dep)
        out["zenoh_retry"] = _retry_of(dep)
        with netns.entered(star.leaves[OPERATOR_HOST]):
            if "mission" in spec.parts:
                say("mission: the asphalt sequence across the hosts ...")
                r = run_mission(star, dep, spec)
                say(
                    f"mission: completed {r.completed}, {r.goals_done}/{r.goals} goals, "
                    f"RMSE {r.goal_rmse_m:.4f} m"
                )
                out["mission"] = asdict(r)
            if "tbf" in spec.parts:
                out["tbf"] = []
                for rate in spec.tbf_rates_bps:
                    say(f"tbf: the mission with the compute link capped at {rate / 1e3:g} kbit/s ...")
                    r = run_mission(star, dep, spec, rate)
                    say(
                        f"tbf {rate / 1e3:g} kbit/s: completed {r.completed}, "
                        f"{r.goals_done}/{r.goals}, brakes {r.brakes}"
                    )
                    out["tbf"].append(asdict(r))
            if "partition" in spec.parts:
                say("partition: the compute link down while driving ...")
                p = run_partition(star, dep, spec)
                say(
                    f"partition: actuator brake after {p.actuator_brake_after_s:.2f} s, "
                    f"latched {p.latched_after_heal}, "
                    f"resumed {p.resumed}"
                )
                out["partition"] = asdict(p)
            if "partition_robot" in spec.parts:
                say("partition_robot: the robot computer's link down while driving ...")
                pr = run_partition_robot(star, dep, spec)
                say(
                    f"partition_robot: watchdog after {pr.watchdog_after_s:.2f} s, "
                    f"v < 1 cm/s after {pr.v_stopped_after_s:.2f} s (bound {pr.v_stop_bound_s:.2f}), "
                    f"latched {pr.latched_after_heal}, resumed {pr.resumed}"
                )
                out["partition_robot"] = asdict(pr)
            if "restart" in spec.parts:
                say("restart: the router killed and started again while driving ...")
                rr = run_restart(star, dep, spec)
                say(f"restart: reconnected {rr.reconnect_after_s}, exited {rr.exited}, resumed {rr.resumed}")
                out["restart"] = asdict(rr)
            if "tls" in spec.parts:
                say(f"tls: {spec.tls_rounds} rounds of plain and secure ...")
                out["tls"] = run_tls(star, dep, spec)
                say(f"tls: {out['tls']['summary']}")
    out["load_after"] = loadavg()
    out["finished_utc"] = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())
    result: dict[str, Any] = finite(out)
    return result


# -- tables --------------------------------------------------------------------------------------------


def _n(value: Any, fmt: str = ".3f") -> str:
    return (
        "n/a"
        if value is None or (isinstance(value, float) and not math.isfinite(value))
        else format(value, fmt)
    )


def _pair(a: Any, b: Any, fmt: str) -> str:
    return f"{_n(a, fmt)} / {_n(b, fmt)}"


def _yes(value: Any) -> str:
    return "yes" if value else "no"


def _partition_table(part: str, p: dict[str, Any], rows: list[list[Any]]) -> str:
    """A partition part's table: its own ``rows``, then what both partitions report after the heal."""
    from services.cli import markdown_table

    rows = [
        *rows,
        [
            "supervisor's first BRAKE (s), reason",
            f"{_n(p['supervisor_brake_after_s'], '.2f')}, {p['supervisor_reason'] or '-'}",
        ],
        ["supervisor heard again after the heal (robot s)", _n(p["supervisor_back_after_heal_s"], ".2f")],
        ["tokens that left during the partition", ", ".join(p["compute_tokens_left"]) or "none"],
        ["latched after the heal", _yes(p["latched_after_heal"])],
        ["stayed at rest until the acknowledge", _yes(p["stayed_at_rest"])],
        [
            "largest speed / yaw rate from the heal to the acknowledge",
            f"{_n(p['max_v_latched_mps'])} m/s / {_n(p['max_omega_latched_radps'], '.4f')} rad/s",
        ],
        [
            "supervisor's commands meanwhile (s, v, omega, mode)",
            "; ".join(f"{c[0]}: {c[1]}, {c[2]}, {c[3]}" for c in p["commands_latched"]) or "-",
        ],
        ["acknowledged through the API", _yes(p["acknowledged"])],
        ["mission resumed", _yes(p["resumed"])],
        ["load before / after", f"{p['load_before']} / {p['load_after']}"],
    ]
    if p["notes"]:
        rows.append(["notes", "; ".join(p["notes"])])
    return f"{part}: {p['link']}\n\n" + markdown_table(["measure", "value"], rows)


def tables(result: dict[str, Any]) -> str:
    """One readable table per part."""
    from services.cli import markdown_table

    parts: list[str] = [
        f"speed {result['speed']:g}, seed {result['seed']}, {result['terrain']}, stand-in localization, "
        f"planner {result['planner']}, profile {result['profile']}; {result['started_utc']} to "
        f"{result.get('finished_utc')} UTC, load {result.get('load_before')} -> {result.get('load_after')}; "
        f"services' reconnection period {json.dumps(result.get('zenoh_retry') or 'Zenoh default')}"
    ]
    missions = ([result["mission"]] if "mission" in result else []) + list(result.get("tbf", []))
    if missions:
        rows = []
        for m in missions:
            t = m.get("traffic") or {}
            rows.append(
                [
                    m["link"],
                    _yes(m["completed"]),
                    f"{m['goals_done']}/{m['goals']}",
                    ", ".join(_n(e, ".4f") for e in m["goal_errors_m"]) or "-",
                    _n(m["goal_rmse_m"], ".4f"),
                    "; ".join(m["brakes"]) or "none",
                    f"{_n(m['pose_to_command_p50_ms'], '.1f')} / {_n(m['pose_to_command_p99_ms'], '.1f')}",
                    m["actuator_stale_episodes"],
                    _pair(t.get("compute_sends_kbit_s"), t.get("compute_receives_kbit_s"), ".0f"),
                    _pair(t.get("compute_sends_packets_s"), t.get("compute_receives_packets_s"), ".0f"),
                    f"{_n(m['robot_s'], '.1f')} / {_n(m['wall_s'], '.1f')}",
                    f"{m['load_before']} / {m['load_after']}",
                    "; ".join(m["notes"]),
                ]
            )
        parts.append(
            markdown_table(
                [
                    "link",
                    "completed",
                    "goals",
                    "goal errors (m)",
                    "RMSE (m)",
                    "supervisor brakes",
                    "pose to command p50 / p99 (ms)",
                    "actuator stale episodes",
                    "compute sends / receives (kbit/s)",
                    "packets/s sent / received",
                    "robot s / wall s",
                    "load before / after",
                    "notes",
                ],
                rows,
            )
        )
        for m in missions:
            if m.get("qdisc"):
                parts.append(f"{m['link']}: qdiscs {json.dumps(m['qdisc'])}")
    p = result.get("partition")
    if p:
        rows = [
            [
                "robot time of the partition (s), v (m/s), omega (rad/s)",
                f"{_n(p['t_partition_s'], '.2f')}, {_n(p['v_partition_mps'])}, "
                f"{_n(p['omega_partition_radps'])}",
            ],
            [
                "actuator's stale-command brake after (s) [T_lost]",
                f"{_n(p['actuator_brake_after_s'], '.2f')} [{_n(p['T_lost_s'], '.2f')}]",
            ],
            ["zero drive output after (s)", _n(p["zero_drive_after_s"], ".2f")],
            ["every desired wheel speed < 1 mm/s after (s)", _n(p["drive_zero_after_s"], ".2f")],
            [
                "speed below 1 cm/s after (s) [bound T_lost + v/a_v^b]",
                f"{_n(p['v_stopped_after_s'], '.2f')} [{_n(p['v_stop_bound_s'], '.2f')}]",
            ],
            [
                "speed below 1 cm/s and yaw rate below 0.01 rad/s after (s) [bound]",
                f"{_n(p['stopped_after_s'], '.2f')} [{_n(p['stop_bound_s'], '.2f')}]",
            ],
            ["at rest (1 s below 5 mm/s, 2 mrad/s) from (s)", _n(p["rest_after_s"], ".2f")],
            ["path after the partition (m)", _n(p["distance_m"])],
            ["v at the heal (m/s)", _n(p["v_at_heal_mps"])],
        ]
        parts.append(_partition_table("partition", p, rows))
    pr = result.get("partition_robot")
    if pr:
        rows = [
            [
                "robot time of the cut (s) [window], v (m/s), omega (rad/s)",
                f"{_n(pr['t_partition_s'], '.2f')} [{_n(pr['cut_window_s'], '.3f')}], "
                f"{_n(pr['v_partition_mps'])}, {_n(pr['omega_partition_radps'])}",
            ],
            [
                "robot's watchdog tripped after (s) [bound watchdog_s + 2 ticks + window]",
                f"{_n(pr['watchdog_after_s'], '.2f')} [{_n(pr['watchdog_bound_s'], '.2f')}]",
            ],
            [
                "speed below 1 cm/s after (s) [bound: + the valves' lag to the deadband, brakes, a frame]",
                f"{_n(pr['v_stopped_after_s'], '.2f')} [{_n(pr['v_stop_bound_s'], '.2f')}]",
            ],
            ["rim speeds at the trip (m/s)", ", ".join(_n(v) for v in pr["rim_at_trip_mps"]) or "-"],
            [
                "speed below 1 cm/s and yaw rate below 0.01 rad/s after (s) [bound: the slower of speed and "
                "yaw, the yaw by the turning resistance alone]",
                f"{_n(pr['stopped_after_s'], '.2f')} [{_n(pr.get('stop_bound_s', math.nan), '.2f')}]",
            ],
            ["at rest (1 s below 5 mm/s, 2 mrad/s) from (s)", _n(pr["rest_after_s"], ".2f")],
            ["path after the cut (m)", _n(pr["distance_m"])],
            [
                "watchdog held until the heal; largest speed / yaw rate from the rest to the heal",
                f"{_yes(pr['watchdog_held'])}; {_n(pr['max_v_partitioned_mps'])} m/s / "
                f"{_n(pr['max_omega_partitioned_radps'], '.4f')} rad/s",
            ],
            [
                "robot's record after the cut / truths inside the partition the observer heard later",
                f"{pr['record_truth_n']} / {pr['observer_truth_in_partition']}",
            ],
            ["robot time of the heal (s)", _n(pr["t_heal_s"], ".2f")],
            [
                "actuator, on the queued wheel states after the heal: stale brake / applied forgotten, "
                "stamped (s)",
                f"{_n(pr['actuator_brake_after_s'], '.2f')} / {_n(pr['actuator_forgot_after_s'], '.2f')}",
            ],
        ]
        parts.append(_partition_table("partition_robot", pr, rows))
    rr = result.get("restart")
    if rr:
        rows = [[s, _n(v, ".2f")] for s, v in sorted(rr["reconnect_after_s"].items(), key=lambda kv: kv[1])]
        rows += [[s, "not back"] for s in rr["not_back"]]
        rows += [
            ["(the observer's own session: first truth)", _n(rr["observer_after_s"], ".2f")],
            ["router down (wall s, kill to listening)", _n(rr["down_wall_s"], ".2f")],
            ["processes that exited", json.dumps(rr["exited"]) if rr["exited"] else "none"],
            ["robot time across the outage (s)", _n(rr["robot_s_across"], ".2f")],
            [
                "displacement across the outage (m) [v^2/2a + v T_s]",
                f"{_n(rr['displacement_m'])} [{_n(rr['goal_m'])}]",
            ],
            ["v at the kill / first heard after (m/s)", f"{_n(rr['v_kill_mps'])} / {_n(rr['v_after_mps'])}"],
            ["robot's watchdog seen tripped after the outage", _yes(rr["watchdog_seen"])],
            ["supervisor after, latched", f"{rr['supervisor_reason'] or '-'}, {_yes(rr['latched'])}"],
            ["stayed at rest until the acknowledge", _yes(rr["stayed_at_rest"])],
            [
                "largest speed / yaw rate while latched",
                f"{_n(rr['max_v_latched_mps'])} m/s / {_n(rr['max_omega_latched_radps'], '.4f')} rad/s",
            ],
            [
                "after the outage (robot s after the kill: v, omega)",
                "; ".join(f"{t[0]}: {t[1]}, {t[2]}" for t in rr["trace"]) or "-",
            ],
            ["acknowledged / resumed", f"{_yes(rr['acknowledged'])} / {_yes(rr['resumed'])}"],
            ["load before / after", f"{rr['load_before']} / {rr['load_after']}"],
        ]
        if rr["notes"]:
            rows.append(["notes", "; ".join(rr["notes"])])
        parts.append(
            f"restart: {rr['link']}\n\n"
            + markdown_table(["service (wall s from the router listening to its token)", "value"], rows)
        )
    tls = result.get("tls")
    if tls:
        rows = [
            [
                r["round"],
                r["mode"],
                f"{_n(r['p50_ms'], '.2f')} / {_n(r['p99_ms'], '.2f')}",
                r["n"],
                f"{_n(r['observer_p50_ms'], '.2f')} / {_n(r['observer_p99_ms'], '.2f')}",
                r["brakes"],
                f"{r['load_before']} / {r['load_after']}",
                "; ".join(r["notes"]),
            ]
            for r in tls["runs"]
        ]
        text = markdown_table(
            [
                "round",
                "router",
                "pose put -> command put p50 / p99 (ms)",
                "samples",
                "observer p50 / p99 (ms)",
                "brakes",
                "load before / after",
                "notes",
            ],
            rows,
        )
        s = tls["summary"]
        text += (
            f"\n\nmedian over rounds: plain p50 {_n(s['plain']['median_of_p50_ms'], '.2f')} ms, p99 "
            f"{_n(s['plain']['median_of_p99_ms'], '.2f')} ms; secure p50 "
            f"{_n(s['secure']['median_of_p50_ms'], '.2f')} ms, "
            f"p99 {_n(s['secure']['median_of_p99_ms'], '.2f')} ms"
        )
        parts.append("tls cost\n\n" + text)
    return "\n\n".join(parts)


def cli_main(args: Any) -> int:
    """``goalreach experiment multihost``: parse the options (services/experiments/cli.py), run, report."""
    from services.cli import emit

    parts = tuple(p.strip() for p in args.parts.split(",") if p.strip())
    try:
        rates = tuple(1e3 * float(r) for r in args.tbf_rates.split(",") if r.strip())
    except ValueError as exc:
        raise SystemExit(f"goalreach experiment multihost: --tbf-rates: {exc}") from exc
    spec = MultihostSpec(
        parts=parts,
        speed=args.speed,
        seed=args.seed,
        terrain=args.terrain,
        goals=args.goals,
        out_dir=args.out,
        tbf_rates_bps=rates,
        tbf_burst_bytes=args.tbf_burst,
        tbf_latency_ms=args.tbf_latency_ms,
        partition_s=args.partition_s,
        restart_down_s=args.restart_down_s,
        tls_rounds=args.tls_rounds,
        tls_seconds=args.tls_seconds,
        zenoh_retry=args.zenoh_retry,
    )
    try:
        result = run_multihost(spec)
    except (MultihostError, netns.NetnsError) as exc:
        raise SystemExit(f"goalreach experiment multihost: {exc}") from exc
    result["markdown"] = tables(result)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "result.json").write_text(json.dumps(result, indent=2, default=str))
    emit(result, args.json, result["markdown"])
    return 0
