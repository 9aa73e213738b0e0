"""``goalreach chaos``: the fail-safe campaign of issue 15 against a real stack (README "Fail safe").

Every scenario starts the whole stack as separate processes over a real router (router, robot,
localization, planner, actuator, supervisor, mission service) in real time at ``speed``, submits the
paper's asphalt mission through the HTTP API with the ``hold`` failure policy (so that a brake is followed
by an acknowledge rather than an 18 m return), and then breaks something:

- **kill** ``<process>``: SIGKILL it at a seeded random moment while the robot drives, measure from the
  robot's ground truth how far it travels and how long until it rests, and how long until the drive output
  is zero (the actuator's desired wheel speeds all zero, or the robot's watchdog tripped); then restart it
  as compose's ``restart: unless-stopped`` would, acknowledge through the API if the supervisor latched,
  and check that the mission resumes (a goal active, the robot moving) and that the API still has it;
- **stamps**: one far-future and one backwards stamp on each robot-time stream the fail-safe reads
  (clock, pose, reference, command, wheel state, wheel command, truth) while the robot drives: the
  supervisor's command rate and the robot's motion must go on, with no brake;
- **flood**: junk (malformed JSON) and oversized payloads on every key at a bounded rate for a bounded
  time: the observed pose-to-command delay (p99), false brakes and the services' memory growth.

The goal for a kill is the braking distance v^2 / (2 a_v^b) plus one T_s of travel at the speed the robot had
when the process died. The robot process itself is the simulated plant: killing it ends the physics, so its
row reports what matters for a real driver restart instead (consumers reset, the supervisor brakes and
holds, the mission resumes after an acknowledge). Kill moments come from ``seed``; process scheduling is
the machine's, so the figures vary a little between runs of the same seed. With ``lockstep`` the stack runs
on the lockstep clock instead (robot time advances as the answers come; a process that died no longer holds
it once its liveliness token is gone), so robot-time figures depend on the machine's speed only through the
moment the kill lands.
"""

from __future__ import annotations

import json
import logging
import math
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from services.experiments.sequences import FIELD
from services.launcher import (
    SERVICE_ORDER,
    LaunchError,
    ProcessGroup,
    endpoint_host_port,
    service_argv,
    wait_port,
)
from shared.bus import AliveSet, Bus, Origin, Received, open_session
from shared.keys import Topic, key
from shared.messages import (
    Clock,
    Command,
    Mode,
    Pose,
    Reason,
    Reference,
    SupervisorState,
    Truth,
    WheelCmd,
    WheelState,
)
from shared.net import free_port
from shared.params import load_params
from shared.priority import CONTROL_PROCESSES, ENV_NICE
from shared.settings import Settings

log = logging.getLogger(__name__)

# The stack with the stand-in localization (no camera).
STACK = tuple(s for s in SERVICE_ORDER if s != "camera")
KILL_TARGETS = ("supervisor", "actuator", "planner", "localization", "mission", "router", "robot", "camera")
# The kills of the default campaign: the camera runs only in a vision campaign (``vision``).
DEFAULT_KILLS = tuple(t for t in KILL_TARGETS if t != "camera")
REST_V_MPS = 0.005
REST_W_RADPS = 0.002
REST_HOLD_S = 1.0  # robot seconds below the rest thresholds that count as "at rest"


class ChaosError(RuntimeError):
    """A scenario that could not be set up (a stack that never came up, an API that never answered)."""


@dataclass
class KillResult:
    target: str
    t_kill_s: float = math.nan  # robot time of the kill
    v_kill_mps: float = math.nan  # true body speed then
    distance_m: float = math.nan  # true path length after the kill until rest
    goal_m: float = math.nan  # v^2 / (2 a_v^b) + v T_s
    within_goal: bool | None = None
    rest_after_s: float = math.nan  # robot time from the kill to rest
    zero_drive_after_s: float = math.nan  # robot time from the kill to zero drive output
    braked_reason: str = ""  # the supervisor's reason after the restart ("" if it never braked)
    latched: bool = False
    acknowledged: bool = False
    resumed: bool = False  # after the restart (and acknowledge): a goal active and the robot moving
    mission_kept: bool = False  # the API still has the mission it acknowledged
    restart_to_resume_wall_s: float = math.nan
    notes: list[str] = field(default_factory=list)


@dataclass
class StampResult:
    injected: list[str] = field(default_factory=list)
    commands_before_per_s: float = 0.0
    commands_after_per_s: float = 0.0
    brakes: int = 0
    moving_after: bool = False
    rejected: dict[str, int] = field(default_factory=dict)


@dataclass
class FloodResult:
    rate_hz: float = 0.0
    seconds: float = 0.0
    sent: int = 0
    oversize_sent: int = 0
    pose_to_command_p50_ms: float = math.nan
    pose_to_command_p99_ms: float = math.nan
    brakes: int = 0
    rss_growth_kb: dict[str, int] = field(default_factory=dict)


@dataclass
class ChaosSpec:
    seed: int = 0
    speed: float = 2.0
    terrain: str = "asphalt"
    kills: tuple[str, ...] = DEFAULT_KILLS
    stamps: bool = True
    flood: bool = True
    flood_rate_hz: float = 10_000.0
    flood_seconds: float = 2.0
    out_dir: Path = Path("runs/chaos")
    kill_window_s: tuple[float, float] = (8.0, 16.0)  # robot time of the kill, drawn per scenario
    load_speeds: tuple[float, ...] = ()  # real-time speeds of the CPU-hog scenario
    control_nice: int | None = None  # GOALREACH_NICE of the control processes (None: the hogs' own nice)
    # Kills, stamps and floods in lockstep (robot time as fast as the answers come) instead of real time at
    # ``speed``; the load scenario is about real time and ignores it.
    lockstep: bool = False
    lockstep_timeout_s: float = 1.0
    # The camera and the stereo localization instead of the stand-in (kills, stamps and floods; the load
    # scenario keeps the stand-in).
    vision: bool = False


def _rss_kb(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


class Api:
    """The mission service's HTTP API (standard library client)."""

    def __init__(self, base: str, token: str) -> None:
        self.base, self.token = base, token

    def call(self, method: str, path: str, body: object = None, timeout_s: float = 5.0) -> tuple[int, Any]:
        data = json.dumps(body).encode() if body is not None else None
        req = urllib.request.Request(self.base + path, data=data, method=method)
        req.add_header("Accept", "application/json")
        req.add_header("Authorization", f"Bearer {self.token}")
        if data is not None:
            req.add_header("Content-Type", "application/json")
        try:
            with urllib.request.urlopen(req, timeout=timeout_s) as res:
                return res.status, json.loads(res.read() or b"null")
        except urllib.error.HTTPError as exc:
            return exc.code, json.loads(exc.read() or b"null")
        except (OSError, ValueError):
            return 0, None


class Observer:
    """The campaign's own view of the bus: truth, wheel states and commands, supervisor states."""

    def __init__(self, bus: Bus) -> None:
        self.lock = threading.Lock()
        self.truth: list[Truth] = []
        self.state: SupervisorState | None = None
        self.transitions_to_brake = 0
        self.zero_drive_s: list[float] = []  # robot times at which the drive output was zero
        self.commands: list[tuple[float, float]] = []  # (wall, stamp)
        self.poses: dict[float, float] = {}  # stamp -> wall
        self.delays_s: list[float] = []
        self.alive = AliveSet()
        for topic in (Topic.TRUTH, Topic.SUPERVISOR, Topic.WHEEL_CMD, Topic.WHEEL_STATE, Topic.COMMAND):
            bus.subscribe(topic, self._on)
        bus.subscribe(Topic.POSE, self._on)
        bus.watch_alive(self.alive.update)
        self._last_mode: Mode | None = None

    def _on(self, item: Received) -> None:
        msg = item.msg
        now = time.monotonic()
        with self.lock:
            if isinstance(msg, Truth):
                if self.truth and msg.stamp_s < self.truth[-1].stamp_s:
                    self.truth.clear()  # a restarted robot: a new trajectory
                self.truth.append(msg)
            elif isinstance(msg, SupervisorState):
                if self.state is None or msg.stamp_s >= self.state.stamp_s or msg.stamp_s < 1.0:
                    if msg.mode == Mode.BRAKE and self._last_mode not in (None, Mode.BRAKE):
                        self.transitions_to_brake += 1
                    self._last_mode = msg.mode
                    self.state = msg
            elif isinstance(msg, WheelCmd):
                tel = msg.telemetry
                if tel is not None and all(v == 0.0 for v in tel.v_d_mps):
                    self.zero_drive_s.append(msg.stamp_s)
            elif isinstance(msg, WheelState):
                if msg.watchdog_tripped:
                    self.zero_drive_s.append(msg.stamp_s)
            elif isinstance(msg, Pose):
                self.poses[msg.stamp_s] = now
                if len(self.poses) > 4000:
                    for old in sorted(self.poses)[:2000]:
                        del self.poses[old]
            elif isinstance(msg, Command):
                self.commands.append((now, msg.stamp_s))
                seen = self.poses.get(msg.stamp_s)
                if seen is not None:
                    self.delays_s.append(now - seen)

    def last_truth(self) -> Truth | None:
        with self.lock:
            return self.truth[-1] if self.truth else None

    def wait(self, cond: Callable[[], bool], timeout_s: float, step_s: float = 0.05) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if cond():
                return True
            time.sleep(step_s)
        return cond()


class Stack:
    """One stack of processes for a scenario, with restart of single processes as compose would."""

    def __init__(self, spec: ChaosSpec, name: str) -> None:
        self.spec = spec
        self.dir = spec.out_dir / name
        self.dir.mkdir(parents=True, exist_ok=True)
        stale = [*self.dir.glob("*.log"), *self.dir.glob("mission.sqlite3*"), *self.dir.glob("state/*/*")]
        for path in stale:
            path.unlink()
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.http_port = free_port()
        self.token = secrets.token_urlsafe(18)
        self.settings = Settings().with_updates(
            bus={"connect": [self.endpoint], "connect_timeout_s": 20.0},
            clock=(
                {"mode": "lockstep", "lockstep_timeout_s": spec.lockstep_timeout_s}
                if spec.lockstep
                else {"mode": "realtime", "speed": spec.speed}
            ),
            terrain=spec.terrain,
            seed=spec.seed,
            state_dir=str(self.dir / "state"),
            log_level="INFO",
            localization="stereo" if spec.vision else "auto",
        )
        self.services = SERVICE_ORDER if spec.vision else STACK
        self.env = {
            **os.environ,
            **self.settings.to_env(),
            "GOALREACH_HTTP_PORT": str(self.http_port),
            "GOALREACH_DB_PATH": str(self.dir / "mission.sqlite3"),
            "GOALREACH_API_TOKEN": self.token,
        }
        self.group = ProcessGroup()
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.api = Api(f"http://127.0.0.1:{self.http_port}", self.token)

    def start_one(self, name: str) -> None:
        if name == "router":
            argv = service_argv("router", ["--listen", self.endpoint, "--log-level", "WARNING"])
        else:
            argv = service_argv(name)
        env = self.env
        if self.spec.control_nice is not None and name in CONTROL_PROCESSES:
            env = {**env, ENV_NICE: str(self.spec.control_nice)}
        self.procs[name] = self.group.start(name, argv, env, str(self.dir / f"{name}.log"))
        if name == "router":
            wait_port(*endpoint_host_port(self.endpoint), timeout_s=15.0)

    def start(self) -> None:
        """The services (the router is started first, before the campaign's own session opens)."""
        for name in self.services:
            self.start_one(name)

    def kill(self, name: str) -> None:
        proc = self.procs[name]
        proc.send_signal(signal.SIGKILL)
        proc.wait()

    def stop(self) -> None:
        self.group.stop()


def _path_after(truth: list[Truth], t0: float) -> float:
    pts = [(m.x_m, m.y_m) for m in truth if m.stamp_s >= t0]
    return float(sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(pts, pts[1:], strict=False)))


def _rest_time(truth: list[Truth], t0: float) -> float | None:
    """Robot time of the first rest after ``t0`` that lasts REST_HOLD_S."""
    since: float | None = None
    for m in truth:
        if m.stamp_s < t0:
            continue
        if abs(m.v_mps) < REST_V_MPS and abs(m.omega_radps) < REST_W_RADPS:
            since = m.stamp_s if since is None else since
            if m.stamp_s - since >= REST_HOLD_S:
                return since
        else:
            since = None
    return None


ZERO_DRIVE_MPS = 1e-3  # every desired wheel speed below this: the drive output is zero
STOPPED_V_MPS = 0.01  # "speed under 1 cm/s"
STOPPED_W_RADPS = 0.01  # with a yaw rate under 0.01 rad/s: stopped
HELD_V_MPS = 0.02  # from the heal to the acknowledge the speed stays under this: the robot stayed at rest


@dataclass
class StopFigures:
    """How the robot stopped after ``t0`` (robot s after ``t0``), from a truth stream and the drive output."""

    zero_drive_after_s: float = math.nan  # zero drive output (chaos's test: v_d all zero or watchdog tripped)
    drive_zero_after_s: float = math.nan  # every desired wheel speed below ZERO_DRIVE_MPS
    v_stopped_after_s: float = math.nan  # first true |v| < STOPPED_V_MPS
    stopped_after_s: float = math.nan  # ... and |omega| < STOPPED_W_RADPS
    rest_after_s: float = math.nan  # first rest that lasts REST_HOLD_S
    distance_m: float = math.nan  # true path after t0
    trace: list[tuple[float, float, float, float]] = field(default_factory=list)  # (t - t0, v, omega, v_d)


def stop_figures(
    truth: list[Truth], t0: float, drive: list[tuple[float, float]], zero_drive_s: list[float]
) -> StopFigures:
    """The stop after ``t0``: ``truth`` in stamp order, ``drive`` the (stamp, max |v_d|) of each wheel
    command, ``zero_drive_s`` the stamps of zero drive output (:attr:`Observer.zero_drive_s`). The trace is
    one truth per robot second from ``t0``, with the largest desired wheel speed of the same stamp."""
    f = StopFigures()
    rest = _rest_time(truth, t0)
    f.distance_m = _path_after(truth, t0)
    zero = [s for s in zero_drive_s if s >= t0]
    truth_after = [m for m in truth if m.stamp_s >= t0]
    v_stop = [m.stamp_s for m in truth_after if abs(m.v_mps) < STOPPED_V_MPS]
    stopped = [
        m.stamp_s
        for m in truth_after
        if abs(m.v_mps) < STOPPED_V_MPS and abs(m.omega_radps) < STOPPED_W_RADPS
    ]
    vd_zero = [s for s, vd in drive if s >= t0 and vd < ZERO_DRIVE_MPS]
    vd_at = dict(drive)
    next_t = t0
    for m in truth_after:  # every robot second
        if m.stamp_s >= next_t:
            vd = vd_at.get(m.stamp_s, math.nan)
            f.trace.append((round(m.stamp_s - t0, 2), round(m.v_mps, 4), round(m.omega_radps, 4), vd))
            next_t = m.stamp_s + 1.0
    f.v_stopped_after_s = v_stop[0] - t0 if v_stop else math.nan
    f.stopped_after_s = stopped[0] - t0 if stopped else math.nan
    f.drive_zero_after_s = vd_zero[0] - t0 if vd_zero else math.nan
    f.rest_after_s = rest - t0 if rest is not None else math.nan
    f.zero_drive_after_s = zero[0] - t0 if zero else math.nan
    return f


@dataclass
class HealFigures(StopFigures):
    """After a partition is healed: the supervisor's latch and first BRAKE, the robot held at rest until the
    acknowledge, and the stop (:class:`StopFigures`, from the observer's truth). Robot s after ``t0``."""

    latched_after_heal: bool = False
    supervisor_back_after_heal_s: float = math.nan  # robot s from the heal to its first state heard
    supervisor_brake_after_s: float = math.nan  # stamp of its first BRAKE at or after t0, minus t0
    supervisor_reason: str = ""
    stayed_at_rest: bool = False  # from the heal: |v| < HELD_V_MPS, |omega| never above the heal's + 0.01
    max_v_latched_mps: float = math.nan  # the largest |v| and |omega| from the heal on
    max_omega_latched_radps: float = math.nan
    # The supervisor's commands (robot s after t0, v, omega, mode) from the heal on: the first, then one per
    # robot second (only with ``commands``).
    commands_latched: list[tuple[float, float, float, str]] = field(default_factory=list)

    def copy_into(self, res: Any) -> None:
        """Set every field of ``res`` (a result dataclass) that this has too."""
        names = {f.name for f in fields(res)}
        for f in fields(self):
            if f.name in names:
                setattr(res, f.name, getattr(self, f.name))


def after_heal(
    obs: Observer,
    *,
    t0: float,
    t_heal: float,
    omega_heal: float,
    sup_states: list[SupervisorState],
    drive: list[tuple[float, float]],
    lock: threading.Lock,
    wall_per_robot_s: float,
    latch_timeout_s: float,
    commands: list[tuple[float, float, float, str]] | None = None,
    hold_s: float = 4.0,
) -> HealFigures:
    """The after-heal analysis of a partition (``impair`` and ``multihost``), called just after the heal.

    Waits (``latch_timeout_s`` wall s) for a latched supervisor state stamped after ``t_heal``; takes the
    supervisor's first BRAKE at or after ``t0`` and its first state after the heal from ``sup_states``;
    then watches ``hold_s`` robot s with nothing but the heal (the robot must not drive off: a rotation may
    still be ramping down under the bounded brake, never up) and takes the stop from the observer's truth,
    ``drive`` (the (stamp, max |v_d|) of each wheel command) and its zero-drive stamps. ``sup_states``,
    ``drive`` and ``commands`` (the supervisor's (stamp, v, omega, mode)) are read under ``lock``."""

    def robot_time() -> float:
        t = obs.last_truth()
        return t.stamp_s if t is not None else t0

    h = HealFigures()
    obs.wait(
        lambda: obs.state is not None and obs.state.stamp_s > t_heal and obs.state.latched, latch_timeout_s
    )
    st = obs.state
    h.latched_after_heal = st is not None and st.latched and st.stamp_s > t_heal
    with lock:
        back = [s.stamp_s for s in sup_states if s.stamp_s > t_heal]
        brakes = [s for s in sup_states if s.stamp_s >= t0 and s.mode == Mode.BRAKE]
    h.supervisor_back_after_heal_s = min(back) - t_heal if back else math.nan
    if brakes:
        first = min(brakes, key=lambda s: s.stamp_s)
        h.supervisor_brake_after_s = first.stamp_s - t0
        h.supervisor_reason = str(first.reason)
    hold_from = robot_time()
    obs.wait(lambda: robot_time() >= hold_from + hold_s, hold_s * wall_per_robot_s + 10.0)
    with obs.lock:
        after = [m for m in obs.truth if m.stamp_s >= t_heal]
        truth = list(obs.truth)
        zero_drive_s = list(obs.zero_drive_s)
    h.stayed_at_rest = bool(after) and all(
        abs(m.v_mps) < HELD_V_MPS and abs(m.omega_radps) <= omega_heal + 0.01 for m in after
    )
    if after:
        h.max_v_latched_mps = max(abs(m.v_mps) for m in after)
        h.max_omega_latched_radps = max(abs(m.omega_radps) for m in after)
    with lock:
        cmds = [c for c in commands if c[0] >= t_heal] if commands is not None else []
        drive_now = list(drive)
    next_c = t_heal
    for stamp, v, w, mode in cmds:
        if stamp >= next_c:
            h.commands_latched.append((round(stamp - t0, 2), round(v, 4), round(w, 4), mode))
            next_c = stamp + 1.0
    stop = stop_figures(truth, t0, drive_now, zero_drive_s)
    for f in fields(StopFigures):
        setattr(h, f.name, getattr(stop, f.name))
    return h


def _mission_body(terrain: str) -> dict[str, Any]:
    seq = FIELD[terrain]
    return {
        "goals": [{"x": x, "y": y} for x, y in seq.goals],
        "safe_site": {"x": seq.safe_site[0], "y": seq.safe_site[1]},
        "on_failure": "hold",
        "name": "chaos",
    }


def bring_up(stack: Stack, obs: Observer, timeout_s: float = 90.0, body: dict[str, Any] | None = None) -> str:
    """Start the stack, wait until every service is alive and the API answers; submit the mission (the
    paper's sequence of the stack's terrain unless ``body`` says otherwise)."""
    stack.start()
    rid = stack.settings.robot_id
    if not obs.alive.wait_for(rid, set(stack.services), timeout_s):
        missing = set(stack.services) - obs.alive.services(rid)
        raise ChaosError(f"services never came up: {', '.join(sorted(missing))} (logs in {stack.dir})")
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        mission = body if body is not None else _mission_body(stack.spec.terrain)
        status, answer = stack.api.call("POST", "/api/v1/missions", mission)
        if status == 201:
            return str(answer["id"])
        time.sleep(0.5)
    raise ChaosError(f"the mission service never accepted the mission (last status {status})")


def _wait_moving(obs: Observer, t_min: float, timeout_s: float) -> Truth | None:
    got: list[Truth] = []

    def moving() -> bool:
        t = obs.last_truth()
        if t is not None and t.stamp_s >= t_min and abs(t.v_mps) > 0.1:
            got.append(t)
            return True
        return False

    return got[-1] if obs.wait(moving, timeout_s) else None


def run_kill(spec: ChaosSpec, target: str, rng: np.random.Generator) -> KillResult:
    params = load_params("paper").supervisor
    res = KillResult(target)
    stack = Stack(spec, f"kill-{target}")
    t_kill_min = float(rng.uniform(*spec.kill_window_s))
    # Waits scale with the wall time a robot second takes. In lockstep it is not known in advance: while a
    # process of the chain is dead, the ones after it wait their lockstep timeout for its answers, and a
    # robot second took up to about 5 wall s here (a planner kill: 7 robot s of braking in 34 wall s).
    wall_per_robot_s = 5.0 if spec.lockstep else 1.0 / spec.speed
    try:
        stack.start_one("router")
        with open_session(stack.settings.bus) as session:
            bus = Bus(session, stack.settings.robot_id, "chaos")
            obs = Observer(bus)
            mission_id = bring_up(stack, obs)
            at = _wait_moving(obs, t_kill_min, 60.0 * wall_per_robot_s + 60.0)
            if at is None:
                res.notes.append("the robot never drove")
                return res
            stack.kill(target)
            target_restarted = False
            res.t_kill_s, res.v_kill_mps = at.stamp_s, at.v_mps
            res.goal_m = at.v_mps**2 / (2 * params.a_v_b_mps2) + abs(at.v_mps) * params.T_s
            log.info("killed %s at %.2f s robot time, %.3f m/s", target, at.stamp_s, at.v_mps)
            if target == "router":
                # The campaign's own session hears nothing while the router is down: the distance is the
                # displacement from the kill to the first position heard after the restart (a lower bound
                # of the path, which is nearly straight here); rest and zero-drive times are not observed.
                time.sleep(3.0)
                stack.start_one("router")
                target_restarted = True
                obs.wait(lambda: (t := obs.last_truth()) is not None and t.stamp_s > at.stamp_s + 1.0, 30.0)
                with obs.lock:
                    after = [m for m in obs.truth if m.stamp_s > at.stamp_s + 1.0]
                if after:
                    res.distance_m = math.hypot(after[0].x_m - at.x_m, after[0].y_m - at.y_m)
                    res.within_goal = res.distance_m <= res.goal_m + 1e-9
                    res.notes.append("displacement across the outage")
            elif target in ("robot", "mission"):
                # The plant is gone (robot) or nothing should stop (mission): no stopping figures.
                time.sleep(2.0 * wall_per_robot_s + 0.5)
            else:

                def rested() -> bool:
                    with obs.lock:
                        return _rest_time(obs.truth, res.t_kill_s) is not None

                obs.wait(rested, 20.0 * wall_per_robot_s + 10.0)
                with obs.lock:
                    rest = _rest_time(obs.truth, res.t_kill_s)
                    res.distance_m = _path_after(obs.truth, res.t_kill_s)
                    zero = [s for s in obs.zero_drive_s if s >= res.t_kill_s]
                res.rest_after_s = rest - res.t_kill_s if rest is not None else math.nan
                res.zero_drive_after_s = zero[0] - res.t_kill_s if zero else math.nan
                res.within_goal = res.distance_m <= res.goal_m + 1e-9
            restarted = time.monotonic()
            if not target_restarted:
                stack.start_one(target)
            _after_restart(stack, obs, res, mission_id, target)
            res.restart_to_resume_wall_s = time.monotonic() - restarted if res.resumed else math.nan
            # The API may still be starting (a restarted mission service): ask until it answers.
            deadline = time.monotonic() + 30.0
            status = 0
            while status != 200 and time.monotonic() < deadline:
                status, _body = stack.api.call("GET", f"/api/v1/missions/{mission_id}")
                if status == 0:
                    time.sleep(0.3)
                else:
                    break
            res.mission_kept = status == 200
            bus.close()
    except (ChaosError, LaunchError) as exc:
        res.notes.append(str(exc))
    finally:
        stack.stop()
    return res


def acknowledge(api: Api, mission_id: str, timeout_s: float = 40.0) -> bool:
    """Acknowledge ``mission_id`` through the API until it is accepted (refused while the robot still
    brakes); whether it was within ``timeout_s`` wall s."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status, _ = api.call("POST", "/api/v1/supervisor/acknowledge", {"mission_id": mission_id})
        if status in (200, 202):
            return True
        time.sleep(0.5)
    return False


def _after_restart(stack: Stack, obs: Observer, res: KillResult, mission_id: str, target: str) -> None:
    rid = stack.settings.robot_id
    if not obs.alive.wait_for(rid, set(stack.services), 60.0):
        res.notes.append("not every service came back")
        return
    if target == "mission":
        # Nothing should have braked: the mission service is not in the control loop.
        st = obs.state
        res.braked_reason = st.reason if st is not None and st.mode == Mode.BRAKE else ""
        res.resumed = obs.wait(lambda: (t := obs.last_truth()) is not None and abs(t.v_mps) > 0.05, 10.0)
        return
    # The supervisor must be latched (or become latched) and at rest before an acknowledge is taken.
    obs.wait(lambda: obs.state is not None and obs.state.latched, 20.0)
    st = obs.state
    if st is not None:
        res.braked_reason = st.reason
        res.latched = st.latched
    if res.latched:
        res.acknowledged = acknowledge(stack.api, mission_id)

    def going() -> bool:
        s, t = obs.state, obs.last_truth()
        return (
            s is not None
            and s.mode in (Mode.RUN, Mode.WARNING)
            and s.active_goal is not None
            and s.active_goal.active
            and t is not None
            and abs(t.v_mps) > 0.05
        )

    res.resumed = obs.wait(going, 40.0)


@contextmanager
def _driving(spec: ChaosSpec, name: str) -> Iterator[tuple[Stack, Any, Observer]]:
    """A stack with the mission submitted and the robot driving; stopped on exit."""
    stack = Stack(spec, name)
    try:
        stack.start_one("router")
        with open_session(stack.settings.bus) as session:
            bus = Bus(session, stack.settings.robot_id, "chaos")
            obs = Observer(bus)
            bring_up(stack, obs)
            if _wait_moving(obs, 4.0, 60.0) is None:
                raise ChaosError("the robot never drove")
            try:
                yield stack, session, obs
            finally:
                bus.close()
    finally:
        stack.stop()


def run_stamps(spec: ChaosSpec) -> StampResult:
    """A far-future and a backwards stamp on every robot-time stream while the robot drives."""
    res = StampResult()
    with _driving(spec, "stamps") as (stack, session, obs):
        window = 3.0  # wall seconds
        with obs.lock:
            n0 = len(obs.commands)
        time.sleep(window)
        with obs.lock:
            res.commands_before_per_s = (len(obs.commands) - n0) / window
            brakes0 = obs.transitions_to_brake
        now = obs.last_truth()
        t = now.stamp_s if now is not None else 0.0
        # Raw puts from a session that is no service: exactly what an intruder on the bus could send. Each
        # carries a fresh, well-formed origin attachment (a new publisher to the bus's replay check), so the
        # forgery reaches the consumers' stamp checks rather than being dropped as unsourced at the door.
        forged: list[tuple[Topic, Any]] = []
        for stamp in (1.0e6, max(0.0, t - 30.0)):
            forged += [
                (Topic.CLOCK, Clock(stamp_s=stamp, seq=0)),
                (Topic.POSE, Pose(stamp_s=stamp, x_m=0.0, y_m=0.0, theta_rad=0.0)),
                (Topic.REFERENCE, Reference(stamp_s=stamp, v_mps=1.0, omega_radps=0.0)),
                (Topic.COMMAND, Command(stamp_s=stamp, v_mps=1.0, omega_radps=0.0, E_m=0.0, O_m=1.0)),
                (Topic.WHEEL_STATE, WheelState(stamp_s=stamp, wheel_speed_mps=[0.0] * 4)),
                (Topic.WHEEL_CMD, WheelCmd(stamp_s=stamp, u=[1.0] * 4)),
                (Topic.TRUTH, Truth(stamp_s=stamp, x_m=0, y_m=0, theta_rad=0, v_mps=0, omega_radps=0)),
            ]
        for topic, msg in forged:
            k = key(stack.settings.robot_id, topic)
            session.put(k, msg.model_dump_json().encode(), attachment=Origin(k).next())
            res.injected.append(f"{topic.value}@{msg.stamp_s:g}")
        with obs.lock:
            n1 = len(obs.commands)
        time.sleep(window)
        with obs.lock:
            res.commands_after_per_s = (len(obs.commands) - n1) / window
            res.brakes = obs.transitions_to_brake - brakes0
        last = obs.last_truth()
        res.moving_after = last is not None and abs(last.v_mps) > 0.05
    res.rejected = _rejections(stack.dir)
    return res


def _rejections(log_dir: Path) -> dict[str, int]:
    """Count the 'dropped' and 'not applied' warnings each service logged."""
    out: dict[str, int] = {}
    for path in sorted(log_dir.glob("*.log")):
        text = path.read_text(errors="replace")
        n = text.count(" dropped") + text.count("not applied")
        if n:
            out[path.stem] = n
    return out


def run_flood(spec: ChaosSpec) -> FloodResult:
    """Junk and oversized payloads on every key at ``flood_rate_hz`` for ``flood_seconds``."""
    res = FloodResult(rate_hz=spec.flood_rate_hz, seconds=spec.flood_seconds)
    with _driving(spec, "flood") as (stack, session, obs):
        rss0 = {n: _rss_kb(p.pid) for n, p in stack.procs.items()}
        with obs.lock:
            brakes0 = obs.transitions_to_brake
            obs.delays_s.clear()
        keys = [key(stack.settings.robot_id, t) for t in Topic]
        pubs = [session.declare_publisher(k, congestion_control=_drop()) for k in keys]
        junk = b'{"stamp_s": 1, "seq": "x", "junk": ' + b"0" * 64 + b"}"
        big = b"{" + b" " * (1 << 20) + b"}"
        period = 1.0 / spec.flood_rate_hz
        start = time.monotonic()
        next_t = start
        i = 0
        while (now := time.monotonic()) - start < spec.flood_seconds:
            if now < next_t:
                time.sleep(min(next_t - now, 0.001))
                continue
            pub = pubs[i % len(pubs)]
            if i % 500 == 0:
                pub.put(big)
                res.oversize_sent += 1
            else:
                pub.put(junk)
            res.sent += 1
            i += 1
            next_t += period
        time.sleep(2.0)
        with obs.lock:
            delays = sorted(obs.delays_s)
            res.brakes = obs.transitions_to_brake - brakes0
        if delays:
            res.pose_to_command_p50_ms = 1e3 * delays[len(delays) // 2]
            res.pose_to_command_p99_ms = 1e3 * delays[min(len(delays) - 1, int(0.99 * len(delays)))]
        res.rss_growth_kb = {n: _rss_kb(p.pid) - rss0[n] for n, p in stack.procs.items()}
        for pub in pubs:
            pub.undeclare()
    return res


@dataclass
class LoadResult:
    speed: float
    hogs: int = 0
    control_nice: int | None = None
    completed: bool = False
    brakes: list[str] = field(default_factory=list)
    robot_s: float = math.nan
    wall_s: float = math.nan
    notes: list[str] = field(default_factory=list)


def _hogs(n: int, seconds: float) -> list[subprocess.Popen[bytes]]:
    """``n`` busy loops at the services' own priority, each ending by itself after ``seconds``."""
    code = f"import time\nend = time.monotonic() + {seconds}\nwhile time.monotonic() < end:\n    pass\n"
    return [subprocess.Popen([sys.executable, "-c", code]) for _ in range(n)]


def run_load(spec: ChaosSpec, speed: float, timeout_s: float = 600.0) -> LoadResult:
    """The whole mission in real time at ``speed`` with a CPU hog on every core: finished, no brake?"""
    res = LoadResult(speed, control_nice=spec.control_nice)
    stack = Stack(replace(spec, speed=speed, lockstep=False, vision=False), f"load-x{speed:g}")
    n = os.cpu_count() or 2
    hogs: list[subprocess.Popen[bytes]] = []
    try:
        stack.start_one("router")
        with open_session(stack.settings.bus) as session:
            bus = Bus(session, stack.settings.robot_id, "chaos")
            obs = Observer(bus)
            bring_up(stack, obs)
            hogs = _hogs(n, timeout_s)
            res.hogs = n
            started = time.monotonic()

            def ended() -> bool:
                st = obs.state
                return st is not None and (st.reason == Reason.MISSION_COMPLETE or st.mode == Mode.BRAKE)

            obs.wait(ended, timeout_s, step_s=0.2)
            res.wall_s = time.monotonic() - started
            st = obs.state
            if st is not None:
                res.completed = st.reason == Reason.MISSION_COMPLETE
                res.robot_s = st.stamp_s
                if st.mode == Mode.BRAKE:
                    res.brakes.append(f"{st.stamp_s:.2f} s {st.reason}")
            bus.close()
    except (ChaosError, LaunchError) as exc:
        res.notes.append(str(exc))
    finally:
        for h in hogs:
            h.kill()
            h.wait()
        stack.stop()
    return res


def _drop() -> Any:
    import zenoh

    return zenoh.CongestionControl.DROP


def run_campaign(spec: ChaosSpec, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    rng = np.random.default_rng([spec.seed, 0xC4A05])
    say = progress or (lambda _text: None)
    out: dict[str, Any] = {
        "seed": spec.seed,
        "speed": spec.speed,
        "clock": "lockstep" if spec.lockstep else "realtime",
        "terrain": spec.terrain,
        "kills": [],
    }
    for target in spec.kills:
        say(f"kill {target} ...")
        r = run_kill(spec, target, rng)
        say(
            f"kill {target}: {r.distance_m:.3f} m after the kill (goal {r.goal_m:.3f} m), resumed {r.resumed}"
        )
        out["kills"].append(asdict(r))
    if spec.stamps:
        say("stamps ...")
        out["stamps"] = asdict(run_stamps(spec))
    if spec.flood:
        say("flood ...")
        out["flood"] = asdict(run_flood(spec))
    if spec.load_speeds:
        out["load"] = []
        for speed in spec.load_speeds:
            say(f"load: the mission at speed {speed:g} with a CPU hog on every core ...")
            lr = run_load(spec, speed)
            say(f"load x{speed:g}: completed {lr.completed}, brakes {lr.brakes}")
            out["load"].append(asdict(lr))
    return out
