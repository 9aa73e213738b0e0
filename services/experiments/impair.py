"""Impaired compute links (issue 14 item 4): the stand-in stack with the compute services behind a relay.

The stack is :class:`services.experiments.chaos.Stack` (router, robot, stand-in localization, planner,
actuator, supervisor, mission service, each its own process, real time at ``speed``). The compute services
(localization, planner, supervisor) are Zenoh clients, so each has one link, to the router; here that link
goes through one :class:`services.experiments.relay.Relay` (each service its own relayed connection or UDP
peer), and the relay's impairment is the row's: ``delay_ms`` one way per direction, plus a uniform
``jitter_ms``, a ``bandwidth_bps`` cap per direction and connection, and on UDP a ``loss`` probability.
The robot, the actuator, the mission service and the campaign's own observer stay on the router directly:
they are the vehicle side.

- :func:`run_impaired` drives the first ``goals`` goals of the paper's asphalt sequence and reports whether
  the mission completed, every transition to BRAKE (robot time and reason), each goal's final error (the
  robot's true position when the supervisor counts the goal done, against the goal) and their RMSE, the
  pose-to-command delay the observer sees, and the relay's counters.
- :func:`run_partition` drives, calls :meth:`Relay.partition` (every compute connection reset, new ones
  refused; on UDP every datagram discarded), measures in robot time until the actuator's drive output is
  zero (its stale-command brake, the only brake that can act while the supervisor is cut off) and until
  the robot rests, heals after ``partition_s`` robot seconds, checks that the robot stays at rest with the
  supervisor latched until an acknowledge through the API, and that the mission then resumes.

With ``udp`` the router also listens on ``udp/127.0.0.1:<port>`` and the compute services connect with
``udp/127.0.0.1:<relay port>`` through the relay's UDP mode, which adds ``loss`` (a seeded draw per
datagram): on TCP a lost segment is only retransmitted, so packet loss needs Zenoh over UDP. Zenoh 1.10's
UDP unicast link is best effort: a publication declared reliable still goes out on it (the transport takes
whatever link it has), once, with no hop-by-hop retransmission; the receiver accepts a gap in the sequence
numbers and drops only late or repeated frames. A batch is at most the link's MTU (65 487 bytes on Linux)
and larger messages are cut into fragments, so losing one datagram loses the whole message. The compute
services run with Zenoh's shared memory off (``COMPUTE_ZENOH_CONFIG``): on one host Zenoh would otherwise
hand every message of 3 KiB or more over shared memory and only a 20-byte descriptor would cross the relay.
Declarations cross the lossy link too and are never repeated: a lost ``DeclareKeyExpr`` makes the router
drop every later put of that publisher ("Route data with unknown scope"), which is why a row notes an
observer that heard no supervisor state, and why the mission waits for the loop to close (a session whose
handshake lost a datagram tries again after a second on a lossy session: ``shared.bus.LOSSY_OPEN_TIMEOUT_MS``,
Zenoh's own open timeout being 10 s). Since this was measured, lossy sessions also beat, refresh their event
subscriptions and respell a silent one (README "Dead routes over a lossy link").

With ``fault`` (``goalreach experiment impair`` sets ``pose_jump`` by default) the mission gets the next goal
of the sequence as a fault leg: once the row's last goal is reached and the robot drives again, the mission
service's API injects the fault ("now"), and the row reports the robot time from its application (the
localization's fault event) to the supervisor's BRAKE and the wall time to the actuator's drive output
reaching zero (every desired wheel speed under 1 mm/s). False brakes are the supervisor's brakes before the
injection plus the actuator's stale-command episodes between the submission and the injection.

:func:`parse_rows` reads a matrix (``"delay=10;udp,loss=0.01;partition"``) and :func:`run_matrix` runs it
(``goalreach experiment impair``).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from services.cliformat import finite
from services.experiments.chaos import (
    STACK,
    ZERO_DRIVE_MPS,
    ChaosError,
    ChaosSpec,
    Observer,
    Stack,
    acknowledge,
    after_heal,
    bring_up,
)
from services.experiments.relay import Relay
from services.experiments.sequences import FIELD
from services.launcher import LaunchError, endpoint_host_port, service_argv, wait_port
from shared.bus import Bus, Received, open_session
from shared.keys import Topic
from shared.messages import POSE_FAULTS, FaultEvent, Mode, Reason, SupervisorState, WheelCmd
from shared.params import ParamsError, load_params
from shared.settings import Settings

log = logging.getLogger(__name__)

COMPUTE = ("localization", "planner", "supervisor")
# The compute services' own Zenoh config (applied before the bus settings, shared/bus.py zenoh_config): no
# shared memory, so that every byte they exchange with the router crosses the relay as it would cross a
# network. With it on, Zenoh on one host passes each message of 3 KiB or more (its transport optimisation's
# message_size_threshold) through shared memory and sends only a descriptor of about 20 bytes.
COMPUTE_ZENOH_CONFIG = "{ transport: { shared_memory: { enabled: false } } }\n"
# Commands answering poses the observer must hear before the mission goes in: the compute loop is closed
# through the relay (over lossy UDP a session can take many seconds to open, and a mission submitted before
# the loop runs ends at once in reference_stale).
LOOP_READY = 20
LOOP_READY_TIMEOUT_S = 90.0


@dataclass
class ImpairSpec:
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    bandwidth_bps: float | None = None
    udp: bool = False  # Zenoh over UDP on the compute links (the relay's UDP mode) instead of TCP
    loss: float = 0.0  # drop probability per datagram (UDP only)
    goals: int = 2
    speed: float = 2.0
    seed: int = 0
    terrain: str = "asphalt"
    profile: str = "paper"  # GOALREACH_PROFILE of every service of the stack
    out_dir: Path = Path("runs/impair")
    timeout_s: float | None = None  # wall seconds for the mission (None: 60 + 150 per goal / speed)
    partition: bool = False  # the partition scenario instead of a mission row
    partition_at_s: float = 8.0  # robot time (at least) of the partition
    partition_s: float = 6.0  # robot seconds the partition lasts
    # A fault of the localization injected through the API after the row's last goal (None: none).
    fault: str | None = None
    fault_magnitude: float | None = 0.5  # pose_jump: metres (README "Fail safe", the paper's 0.5 m)
    fault_duration_s: float | None = 0.25  # robot s, as `goalreach experiment` injects it
    fault_wait_s: float = 30.0  # robot s after the last goal at most before injecting (driving or not)
    fault_watch_s: float = 20.0  # robot s watched after the injection for the brake and the zero drive

    @property
    def link_kind(self) -> str:
        return "udp" if self.udp else "tcp"

    def impairment(self) -> str:
        """The relay's impairment in words (``none`` for a relay that only forwards)."""
        parts = []
        if self.delay_ms:
            parts.append(f"delay {self.delay_ms:g} ms each way")
        if self.jitter_ms:
            parts.append(f"+ jitter uniform [0, {self.jitter_ms:g}) ms")
        if self.loss:
            parts.append(f"loss {100 * self.loss:g} % per datagram (seed {self.seed})")
        if self.bandwidth_bps:
            parts.append(f"cap {self.bandwidth_bps:g} B/s per direction and connection")
        if self.partition:
            parts.append(f"partition {self.partition_s:g} robot s")
        return ", ".join(parts) or "none"

    def link(self) -> str:
        return f"{self.link_kind.upper()} relay on the compute links: {self.impairment()}"

    def mission_timeout_s(self) -> float:
        return self.timeout_s if self.timeout_s is not None else 60.0 + 150.0 * self.goals / self.speed


@dataclass
class FaultResult:
    """The supervisor's and the actuator's reaction to the fault injected after the row's last goal."""

    kind: str
    magnitude: float | None
    fault_id: str = ""
    injected_robot_s: float = math.nan  # robot time (the observer's last truth) when the API accepted it
    v_at_injection_mps: float = math.nan
    omega_at_injection_radps: float = math.nan
    applied_robot_s: float = math.nan  # the localization's "applied" fault event, robot time
    brake_robot_s: float = math.nan  # the supervisor's first BRAKE at or after the application
    brake_reason: str = ""
    reaction_robot_s: float = math.nan  # brake_robot_s - applied_robot_s
    zero_drive_robot_s: float = math.nan  # first wheel command with every |v_d| < 1 mm/s, robot time
    zero_drive_after_wall_s: float = math.nan  # wall s from the injection request to that wheel command
    zero_drive_after_robot_s: float = math.nan  # zero_drive_robot_s - applied_robot_s
    api_detection_latency_s: float | None = None  # the mission service's own figure (GET /faults/{id})
    notes: list[str] = field(default_factory=list)


@dataclass
class ImpairResult:
    link: str
    completed: bool = False  # the mission complete; with a fault leg: every goal of the row reached
    goals_done: int = 0
    brakes: list[str] = field(default_factory=list)  # "<robot s> s <reason>" per transition to BRAKE
    brakes_before_fault: int = 0  # the supervisor's transitions to BRAKE before the injection (false)
    goal_errors_m: list[float] = field(default_factory=list)
    goal_rmse_m: float = math.nan
    robot_s: float = math.nan
    wall_s: float = math.nan
    pose_to_command_p50_ms: float = math.nan
    pose_to_command_p99_ms: float = math.nan
    # The actuator's own brake (README "Fail safe"): it logs one warning each time it goes from a fresh
    # command to answering a wheel state with the bounded deceleration because the latest command is older
    # than command_fresh_periods T_s in robot time; these are the episodes, counted from its log: all, from
    # the submission on, and from the submission to the injection (the false ones).
    actuator_stale_episodes: int = 0
    actuator_stale_episodes_mission: int = 0
    actuator_stale_episodes_before_fault: int = 0
    false_brakes: int = 0  # brakes_before_fault + actuator_stale_episodes_before_fault
    fault: FaultResult | None = None
    # Wall s from starting the services to the control loop closing through the relay (the observer hears
    # LOOP_READY commands answering poses); the mission is submitted only then.
    loop_ready_wall_s: float = math.nan
    # Supervisor states the observer heard: none at all on a lossy UDP link means that route is gone for the
    # session (a declaration lost on the way is never sent again), whatever the loop itself does.
    supervisor_states_heard: int = 0
    relay: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


_STALE = re.compile(r"no fresh command at ([0-9.]+) s")


def _stale_brakes(log_path: Path, t_from: float, t_to: float = math.inf) -> tuple[int, int, int]:
    """Episodes of the actuator's stale-command brake in its log: all, at or after ``t_from``, and in
    ``[t_from, t_to)``."""
    try:
        text = log_path.read_text(errors="replace")
    except OSError:
        return 0, 0, 0
    stamps = [float(m.group(1)) for m in _STALE.finditer(text)]
    return (
        len(stamps),
        sum(1 for t in stamps if t >= t_from),
        sum(1 for t in stamps if t_from <= t < t_to),
    )


@dataclass
class PartitionResult:
    link: str
    t_partition_s: float = math.nan  # robot time of the partition
    v_partition_mps: float = math.nan
    zero_drive_after_s: float = math.nan  # robot time from the partition to zero drive output (chaos's test)
    drive_zero_after_s: float = math.nan  # ... to every desired wheel speed below 1 mm/s
    stopped_after_s: float = math.nan  # ... to the first true |v| < 1 cm/s and |omega| < 0.01 rad/s
    v_at_heal_mps: float = math.nan  # true body speed when the link heals
    trace: list[tuple[float, float, float, float]] = field(
        default_factory=list
    )  # (t - t0, v, omega, max v_d)
    rest_after_s: float = math.nan
    distance_m: float = math.nan  # true path after the partition until rest
    supervisor_brake_after_s: float = math.nan  # stamp of its first BRAKE after the partition, minus t
    supervisor_reason: str = ""
    supervisor_back_after_heal_s: float = math.nan  # robot time from the heal to its first state heard
    latched_after_heal: bool = False
    stayed_at_rest: bool = False  # from the heal until the acknowledge
    acknowledged: bool = False
    resumed: bool = False
    relay: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def _free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nothing is bound to now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class ImpairedStack(Stack):
    """A chaos stack whose compute services join the router through ``compute_endpoint``.

    Every service runs with ``profile``; with ``udp`` the router listens on a UDP endpoint too
    (``udp_endpoint``), the one the relay forwards to."""

    def __init__(self, spec: ChaosSpec, name: str, profile: str = "paper", udp: bool = False) -> None:
        super().__init__(spec, name)
        self.settings = self.settings.with_updates(profile=profile)
        self.env = {**self.env, **self.settings.to_env()}
        self.compute_endpoint: str | None = None
        self.udp_endpoint = f"udp/127.0.0.1:{_free_udp_port()}" if udp else None
        self.compute_config = self.dir / "compute-zenoh.json5"
        self.compute_config.write_text(COMPUTE_ZENOH_CONFIG)
        # Called after every service is started, before bring_up waits for them and submits the mission.
        self.after_start: Callable[[], None] | None = None

    def start(self) -> None:
        super().start()
        if self.after_start is not None:
            self.after_start()

    def start_one(self, name: str) -> None:
        if name == "router" and self.udp_endpoint is not None:
            listen = ["--listen", self.endpoint, "--listen", self.udp_endpoint]
            argv = service_argv("router", [*listen, "--log-level", "WARNING"])
            self.procs[name] = self.group.start(name, argv, self.env, str(self.dir / "router.log"))
            wait_port(*endpoint_host_port(self.endpoint), timeout_s=15.0)
        elif name in COMPUTE and self.compute_endpoint is not None:
            saved = self.env
            self.env = {
                **saved,
                "GOALREACH_ZENOH_CONNECT": self.compute_endpoint,
                "GOALREACH_ZENOH_CONFIG": str(self.compute_config),
            }
            try:
                super().start_one(name)
            finally:
                self.env = saved
        else:
            super().start_one(name)


class _Goals:
    """Each goal's final error: the true position when the supervisor's goals_done count goes up."""

    def __init__(self, obs: Observer, goals: list[tuple[float, float]]) -> None:
        self.obs, self.goals = obs, goals
        self.lock = threading.Lock()
        self.errors: list[float] = []
        self.brakes: list[tuple[float, str]] = []
        self.states = 0  # supervisor states heard
        self._done = 0
        self._mode: Mode | None = None

    @property
    def done(self) -> int:
        with self.lock:
            return self._done

    def on(self, item: Received) -> None:
        msg = item.msg
        if not isinstance(msg, SupervisorState):
            return
        with self.lock:
            self.states += 1
            if msg.mode == Mode.BRAKE and self._mode not in (None, Mode.BRAKE):
                self.brakes.append((msg.stamp_s, str(msg.reason)))
            self._mode = msg.mode
            while msg.goals_done > self._done and self._done < len(self.goals):
                t = self.obs.last_truth()
                gx, gy = self.goals[self._done]
                self.errors.append(math.hypot(t.x_m - gx, t.y_m - gy) if t is not None else math.nan)
                self._done += 1


class _FaultWatch:
    """Wheel commands (wall time, stamp, max |v_d|) and the localization's fault events, as heard."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.drive: list[tuple[float, float, float]] = []
        self.events: list[FaultEvent] = []

    def on_cmd(self, item: Received) -> None:
        tel = item.msg.telemetry if isinstance(item.msg, WheelCmd) else None
        if tel is not None:
            with self.lock:
                self.drive.append((time.monotonic(), item.msg.stamp_s, max(abs(v) for v in tel.v_d_mps)))

    def on_event(self, item: Received) -> None:
        if isinstance(item.msg, FaultEvent):
            with self.lock:
                self.events.append(item.msg)

    def applied(self, fault_id: str) -> float | None:
        with self.lock:
            for e in self.events:
                if e.fault_id == fault_id and e.action == "applied":
                    return e.stamp_s
        return None


def _wait_loop(obs: Observer, res: ImpairResult) -> None:
    """Wait until the compute loop answers poses with commands (``res.loop_ready_wall_s``), or note it."""
    started = time.monotonic()

    def closed() -> bool:
        with obs.lock:
            return len(obs.delays_s) >= LOOP_READY

    if obs.wait(closed, LOOP_READY_TIMEOUT_S, step_s=0.1):
        res.loop_ready_wall_s = time.monotonic() - started
    else:
        res.notes.append(
            f"the control loop did not close in {LOOP_READY_TIMEOUT_S:g} s (a lost declaration?)"
        )


def _chaos_spec(spec: ImpairSpec) -> ChaosSpec:
    return ChaosSpec(seed=spec.seed, speed=spec.speed, terrain=spec.terrain, out_dir=spec.out_dir)


def _row_goals(spec: ImpairSpec) -> list[tuple[float, float]]:
    return list(FIELD[spec.terrain].goals[: spec.goals])


def _body(spec: ImpairSpec) -> dict[str, Any]:
    seq = FIELD[spec.terrain]
    # With a fault, the next goal of the sequence is the leg on which it is injected (the row's goals are
    # over by then, so their errors are the fault-free ones).
    n = spec.goals + (1 if spec.fault else 0)
    return {
        "goals": [{"x": x, "y": y} for x, y in seq.goals[:n]],
        "safe_site": {"x": seq.safe_site[0], "y": seq.safe_site[1]},
        "on_failure": "hold",
        "name": "impair",
    }


def _relay_for(stack: ImpairedStack, spec: ImpairSpec) -> Relay:
    target = stack.udp_endpoint if spec.udp and stack.udp_endpoint is not None else stack.endpoint
    return Relay(
        endpoint_host_port(target),
        udp=spec.udp,
        delay_ms=spec.delay_ms,
        jitter_ms=spec.jitter_ms,
        loss=spec.loss,
        bandwidth_bps=spec.bandwidth_bps,
        seed=spec.seed,
    )


def _quantile_ms(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    s = sorted(values)
    return 1e3 * s[min(len(s) - 1, int(q * len(s)))]


def _stack_name(spec: ImpairSpec, kind: str) -> str:
    name = f"{kind}-{spec.link_kind}-d{spec.delay_ms:g}-j{spec.jitter_ms:g}-b{spec.bandwidth_bps or 0:g}"
    name += f"-l{spec.loss:g}" if spec.udp else ""
    return name + (f"-{Path(spec.profile).stem}" if spec.profile != "paper" else "")


def _inject(
    stack: ImpairedStack,
    obs: Observer,
    track: _Goals,
    watch: _FaultWatch,
    spec: ImpairSpec,
    mission_id: str,
) -> FaultResult:
    """Inject ``spec.fault`` now through the API; the supervisor's brake and the zero drive after it."""
    assert spec.fault is not None
    res = FaultResult(spec.fault, spec.fault_magnitude)
    body: dict[str, Any] = {"kind": spec.fault, "trigger": {"type": "now"}, "mission_id": mission_id}
    if spec.fault_magnitude is not None:
        body["magnitude"] = spec.fault_magnitude
    if spec.fault_duration_s is not None:
        body["duration_s"] = spec.fault_duration_s
    wall0 = time.monotonic()
    status, answer = stack.api.call("POST", "/api/v1/faults", body)
    at = obs.last_truth()
    if status != 201 or not isinstance(answer, dict):
        res.notes.append(f"the API refused the fault: {status} {answer}")
        return res
    res.fault_id = str(answer["id"])
    res.injected_robot_s = at.stamp_s if at is not None else math.nan
    res.v_at_injection_mps = at.v_mps if at is not None else math.nan
    res.omega_at_injection_radps = at.omega_radps if at is not None else math.nan
    watch_wall_s = spec.fault_watch_s / spec.speed + 10.0
    obs.wait(lambda: watch.applied(res.fault_id) is not None, 5.0 / spec.speed + 5.0)
    applied = watch.applied(res.fault_id)
    if applied is not None:
        res.applied_robot_s = applied
    else:  # on a lossy link the event itself may be lost
        res.notes.append("no 'applied' fault event heard: times from the injection request instead")
    t0 = applied if applied is not None else res.injected_robot_s
    if not math.isfinite(t0):
        res.notes.append("no robot time at the injection")
        return res

    def brake() -> tuple[float, str] | None:
        with track.lock:
            after = [b for b in track.brakes if b[0] >= t0]
        return after[0] if after else None

    def zero() -> tuple[float, float] | None:
        with watch.lock:
            for wall, stamp, vd in watch.drive:
                if wall >= wall0 and stamp >= t0 and vd < ZERO_DRIVE_MPS:
                    return wall, stamp
        return None

    obs.wait(lambda: brake() is not None and zero() is not None, watch_wall_s)
    b, z = brake(), zero()
    if b is not None:
        res.brake_robot_s, res.brake_reason = b
        res.reaction_robot_s = b[0] - t0
    else:
        res.notes.append("no supervisor BRAKE after the fault in the watch")
    if z is not None:
        res.zero_drive_after_wall_s = z[0] - wall0
        res.zero_drive_robot_s = z[1]
        res.zero_drive_after_robot_s = z[1] - t0
    else:
        res.notes.append("the drive output never reached zero in the watch")
    status, answer = stack.api.call("GET", f"/api/v1/faults/{res.fault_id}")
    if status == 200 and isinstance(answer, dict):
        res.api_detection_latency_s = answer.get("detection_latency_s")
    return res


def run_impaired(spec: ImpairSpec) -> ImpairResult:
    """The first ``spec.goals`` goals with the compute links behind the relay (and the fault after the
    last one when ``spec.fault``): one row of the table."""
    res = ImpairResult(spec.link())
    stack = ImpairedStack(_chaos_spec(spec), _stack_name(spec, "impair"), spec.profile, spec.udp)
    goals = _row_goals(spec)
    t_submit, t_fault = math.inf, math.inf
    delays: list[float] = []
    try:
        stack.start_one("router")
        with _relay_for(stack, spec) as relay:
            stack.compute_endpoint = f"{spec.link_kind}/127.0.0.1:{relay.listen_port}"
            with open_session(stack.settings.bus) as session:
                bus = Bus(session, stack.settings.robot_id, "impair")
                obs = Observer(bus)
                track = _Goals(obs, goals)
                watch = _FaultWatch()
                bus.subscribe(Topic.SUPERVISOR, track.on)
                bus.subscribe(Topic.WHEEL_CMD, watch.on_cmd)
                bus.subscribe(Topic.FAULT_EVENT, watch.on_event)
                stack.after_start = lambda: _wait_loop(obs, res)
                mission_id = bring_up(stack, obs, body=_body(spec))
                started = time.monotonic()
                first = obs.last_truth()
                t_submit = first.stamp_s if first is not None else 0.0

                def latched() -> bool:
                    st = obs.state
                    return st is not None and st.mode == Mode.BRAKE and st.latched

                def ended() -> bool:
                    st = obs.state
                    if spec.fault:
                        return track.done >= len(goals) or latched()
                    return st is not None and (st.reason == Reason.MISSION_COMPLETE or latched())

                obs.wait(ended, spec.mission_timeout_s(), step_s=0.2)
                res.goals_done = track.done
                if spec.fault and track.done >= len(goals) and not latched():
                    t_last = obs.last_truth()
                    t_goal = t_last.stamp_s if t_last is not None else 0.0

                    def leaving() -> bool:  # the robot on its way to the next goal, or waited long enough
                        t = obs.last_truth()
                        return t is not None and (
                            abs(t.v_mps) > 0.05 or t.stamp_s > t_goal + spec.fault_wait_s
                        )

                    obs.wait(leaving, spec.fault_wait_s / spec.speed + 10.0)
                    res.fault = _inject(stack, obs, track, watch, spec, mission_id)
                    t_fault = res.fault.applied_robot_s
                    if not math.isfinite(t_fault):
                        t_fault = res.fault.injected_robot_s
                res.wall_s = time.monotonic() - started
                st = obs.state
                if st is not None:
                    res.robot_s = st.stamp_s
                    res.completed = (
                        track.done >= len(goals) if spec.fault else st.reason == Reason.MISSION_COMPLETE
                    )
                    if not res.completed:
                        res.notes.append(f"ended in {st.mode} ({st.reason}), mission {mission_id}")
                else:
                    res.notes.append("the observer heard no supervisor state (its route lost?)")
                with track.lock:
                    res.supervisor_states_heard = track.states
                    res.brakes = [f"{t:.2f} s {r}" for t, r in track.brakes]
                    res.brakes_before_fault = sum(1 for t, _ in track.brakes if t < t_fault)
                    res.goal_errors_m = list(track.errors)
                with obs.lock:
                    delays = list(obs.delays_s)
                bus.close()
            res.relay = relay.stats()
        errs = [e for e in res.goal_errors_m if math.isfinite(e)]
        if errs:
            res.goal_rmse_m = math.sqrt(sum(e * e for e in errs) / len(errs))
        res.pose_to_command_p50_ms = _quantile_ms(delays, 0.5)
        res.pose_to_command_p99_ms = _quantile_ms(delays, 0.99)
    except (ChaosError, LaunchError) as exc:
        res.notes.append(str(exc))
    finally:
        stack.stop()
    (
        res.actuator_stale_episodes,
        res.actuator_stale_episodes_mission,
        res.actuator_stale_episodes_before_fault,
    ) = _stale_brakes(stack.dir / "actuator.log", t_submit, t_fault)
    res.false_brakes = res.brakes_before_fault + res.actuator_stale_episodes_before_fault
    return res


def run_partition(spec: ImpairSpec) -> PartitionResult:
    """Partition the compute links while driving; brake, latch, heal, acknowledge, resume."""
    res = PartitionResult(spec.link() + " (TCP: reset + refuse; UDP: every datagram discarded)")
    stack = ImpairedStack(_chaos_spec(spec), _stack_name(spec, "partition"), spec.profile, spec.udp)
    wall_per_robot_s = 1.0 / spec.speed
    try:
        stack.start_one("router")
        with _relay_for(stack, spec) as relay:
            stack.compute_endpoint = f"{spec.link_kind}/127.0.0.1:{relay.listen_port}"
            with open_session(stack.settings.bus) as session:
                bus = Bus(session, stack.settings.robot_id, "impair")
                obs = Observer(bus)
                sup_states: list[SupervisorState] = []
                lock = threading.Lock()

                def on_sup(item: Received) -> None:
                    if isinstance(item.msg, SupervisorState):
                        with lock:
                            sup_states.append(item.msg)

                drive: list[tuple[float, float]] = []  # (stamp, max |v_d|) of each wheel command

                def on_cmd(item: Received) -> None:
                    tel = item.msg.telemetry if isinstance(item.msg, WheelCmd) else None
                    if tel is not None:
                        with lock:
                            drive.append((item.msg.stamp_s, max(abs(v) for v in tel.v_d_mps)))

                bus.subscribe(Topic.SUPERVISOR, on_sup)
                bus.subscribe(Topic.WHEEL_CMD, on_cmd)
                mission_id = bring_up(stack, obs, body=_body(replace(spec, fault=None)))

                def moving_late() -> bool:
                    t = obs.last_truth()
                    return t is not None and t.stamp_s >= spec.partition_at_s and abs(t.v_mps) > 0.1

                if not obs.wait(moving_late, 60.0 * wall_per_robot_s + 60.0):
                    raise ChaosError("the robot never drove")
                at = obs.last_truth()
                assert at is not None
                relay.partition()
                res.t_partition_s, res.v_partition_mps = at.stamp_s, at.v_mps
                t0 = at.stamp_s

                def robot_time() -> float:
                    t = obs.last_truth()
                    return t.stamp_s if t is not None else t0

                obs.wait(
                    lambda: robot_time() >= t0 + spec.partition_s, spec.partition_s * wall_per_robot_s + 30.0
                )
                t = obs.last_truth()
                res.v_at_heal_mps = t.v_mps if t is not None else math.nan
                relay.heal()
                t_heal = robot_time()
                omega_heal = abs(t.omega_radps) if t is not None else 0.0
                rid = stack.settings.robot_id
                if not obs.alive.wait_for(rid, set(STACK), 30.0):
                    res.notes.append("not every service came back after the heal")
                after_heal(
                    obs,
                    t0=t0,
                    t_heal=t_heal,
                    omega_heal=omega_heal,
                    sup_states=sup_states,
                    drive=drive,
                    lock=lock,
                    wall_per_robot_s=wall_per_robot_s,
                    latch_timeout_s=20.0,
                ).copy_into(res)
                res.acknowledged = acknowledge(stack.api, mission_id)

                def going() -> bool:
                    s, t = obs.state, obs.last_truth()
                    return (
                        s is not None
                        and s.mode in (Mode.RUN, Mode.WARNING)
                        and t is not None
                        and abs(t.v_mps) > 0.05
                    )

                res.resumed = obs.wait(going, 40.0)
                bus.close()
            res.relay = relay.stats()
    except (ChaosError, LaunchError) as exc:
        res.notes.append(str(exc))
    finally:
        stack.stop()
    return res


class RowSpecError(ValueError):
    """A matrix row that cannot be run, with the row and what was expected."""


ROW_KEYS = {
    "delay": "one-way delay per direction, ms (>= 0)",
    "jitter": "extra uniform delay in [0, J) ms per chunk or datagram (>= 0)",
    "bw": "bandwidth cap per direction and connection, bytes/s (> 0)",
    "loss": "drop probability per datagram in [0, 1] (needs udp)",
    "profile": "parameter profile of every service (a name under shared/profiles or a TOML path)",
    "speed": "robot seconds per wall second (> 0)",
    "goals": "the first N goals of the asphalt sequence (>= 1)",
    "seed": "simulation, loss and jitter seed (integer)",
    "fault": "pose fault injected after the last goal (pose_jump, ...; none: no fault)",
    "partition_s": "with partition: robot seconds the partition lasts (> 0)",
}
ROW_FLAGS = {
    "tcp": "Zenoh over TCP on the compute links (the default)",
    "udp": "Zenoh over UDP on the compute links (the relay's UDP mode)",
    "partition": "the partition scenario instead of a mission row",
}


def _number(row: str, key: str, text: str, ok: Callable[[float], bool], want: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise RowSpecError(f"row {row!r}: {key}={text!r} is not a number ({want})") from None
    if not math.isfinite(value) or not ok(value):
        raise RowSpecError(f"row {row!r}: {key}={text} is out of range ({want})")
    return value


def parse_row(text: str, base: ImpairSpec) -> ImpairSpec:
    """One row, ``"udp,loss=0.01"`` (comma-separated ``key=value`` and flags), over ``base``."""
    row = text.strip()
    if not row:
        raise RowSpecError("an empty row (two ';' in a row, or a ';' at the end?)")
    spec = replace(base)
    seen: set[str] = set()
    link: str | None = None
    for token in (t.strip() for t in row.split(",")):
        key, eq, value = token.partition("=")
        key, value = key.strip(), value.strip()
        if not key:
            raise RowSpecError(f"row {row!r}: an empty item (expected key=value or a flag)")
        if key in seen:
            raise RowSpecError(f"row {row!r}: {key} given twice")
        seen.add(key)
        if not eq:
            if key not in ROW_FLAGS:
                known = ", ".join([*ROW_FLAGS, *(f"{k}=" for k in ROW_KEYS)])
                raise RowSpecError(f"row {row!r}: unknown flag {key!r} (known: {known})")
            if key in ("tcp", "udp"):
                if link is not None:
                    raise RowSpecError(f"row {row!r}: both tcp and udp")
                link = key
                spec.udp = key == "udp"
            else:
                spec.partition = True
            continue
        if key not in ROW_KEYS:
            known = ", ".join([*(f"{k}=" for k in ROW_KEYS), *ROW_FLAGS])
            raise RowSpecError(f"row {row!r}: unknown key {key!r} (known: {known})")
        if not value:
            raise RowSpecError(f"row {row!r}: {key}= has no value ({ROW_KEYS[key]})")
        if key == "delay":
            spec.delay_ms = _number(row, key, value, lambda v: v >= 0, ROW_KEYS[key])
        elif key == "jitter":
            spec.jitter_ms = _number(row, key, value, lambda v: v >= 0, ROW_KEYS[key])
        elif key == "bw":
            spec.bandwidth_bps = _number(row, key, value, lambda v: v > 0, ROW_KEYS[key])
        elif key == "loss":
            spec.loss = _number(row, key, value, lambda v: 0 <= v <= 1, ROW_KEYS[key])
        elif key == "speed":
            spec.speed = _number(row, key, value, lambda v: v > 0, ROW_KEYS[key])
        elif key == "partition_s":
            spec.partition_s = _number(row, key, value, lambda v: v > 0, ROW_KEYS[key])
        elif key in ("goals", "seed"):
            try:
                n = int(value)
            except ValueError:
                raise RowSpecError(f"row {row!r}: {key}={value!r} is not an integer") from None
            if key == "goals":
                spec.goals = n
            else:
                spec.seed = n
        elif key == "profile":
            spec.profile = value
        elif key == "fault":
            spec.fault = None if value == "none" else value
    check_spec(spec, row)
    return spec


def check_spec(spec: ImpairSpec, row: str = "") -> None:
    """Raise :class:`RowSpecError` if ``spec`` cannot run (``row`` names it in the message)."""
    where = f"row {row!r}: " if row else ""
    if spec.loss and not spec.udp:
        raise RowSpecError(f"{where}loss needs udp (TCP retransmits a lost segment: only delay)")
    n_seq = len(FIELD[spec.terrain].goals)
    leg = 1 if spec.fault and not spec.partition else 0
    if not 1 <= spec.goals <= n_seq - leg:
        extra = " (one more is the fault's leg)" if leg else ""
        raise RowSpecError(f"{where}goals must be between 1 and {n_seq - leg}, got {spec.goals}{extra}")
    if spec.fault is not None:
        kinds = sorted(k.value for k in POSE_FAULTS)
        if spec.fault not in kinds:
            raise RowSpecError(f"{where}fault {spec.fault!r} is not a pose fault (one of {', '.join(kinds)})")
    try:
        load_params(spec.profile)
    except ParamsError as exc:
        raise RowSpecError(f"{where}{exc}") from None


def parse_rows(text: str, base: ImpairSpec) -> list[ImpairSpec]:
    """The matrix ``"delay=10;udp,loss=0.01;partition"``: rows separated by ';', each over ``base``."""
    if not text.strip():
        raise RowSpecError("no rows (expected e.g. 'delay=10;udp,loss=0.01;partition')")
    return [parse_row(part, base) for part in text.split(";")]


def row_spec(spec: ImpairSpec) -> str:
    """The row back as text (the form :func:`parse_row` reads)."""
    parts = [spec.link_kind]
    if spec.delay_ms:
        parts.append(f"delay={spec.delay_ms:g}")
    if spec.jitter_ms:
        parts.append(f"jitter={spec.jitter_ms:g}")
    if spec.bandwidth_bps:
        parts.append(f"bw={spec.bandwidth_bps:g}")
    if spec.udp:
        parts.append(f"loss={spec.loss:g}")
    if spec.partition:
        parts += ["partition", f"partition_s={spec.partition_s:g}"]
    parts += [f"speed={spec.speed:g}", f"goals={spec.goals}", f"seed={spec.seed}", f"profile={spec.profile}"]
    if not spec.partition:
        parts.append(f"fault={spec.fault or 'none'}")
    return ",".join(parts)


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def run_row(spec: ImpairSpec) -> dict[str, Any]:
    """One row with what names it (link, impairment, speed, seed, localization, planner, profile), the
    1-minute load average before and after, and its result."""
    head: dict[str, Any] = {
        "row": row_spec(spec),
        "kind": "partition" if spec.partition else "mission",
        "link": spec.link_kind,
        "impairment": spec.impairment(),
        "speed": spec.speed,
        "seed": spec.seed,
        "goals": spec.goals,
        "terrain": spec.terrain,
        "localization": "standin",
        "planner": Settings().planner,  # the planner service's default, which the chaos stack keeps
        "profile": spec.profile,
        "fault": None if spec.partition else spec.fault,
        "started_utc": datetime.now(UTC).strftime("%Y-%m-%d %H:%M:%S"),
        "load_before": _load(),
    }
    result: Any = run_partition(spec) if spec.partition else run_impaired(spec)
    head["load_after"] = _load()
    head["ended_utc"] = datetime.now(UTC).strftime("%Y-%m-%d %H:%M:%S")
    head["result"] = finite(asdict(result))
    return head


def run_matrix(rows: list[ImpairSpec], out_dir: Path) -> dict[str, Any]:
    """Every row in turn, each stack's logs in ``out_dir/<i>-<row>``; result.json and a plot there."""
    out_dir.mkdir(parents=True, exist_ok=True)
    out: dict[str, Any] = {"rows": [], "out_dir": str(out_dir)}
    for i, spec in enumerate(rows, 1):
        spec = replace(spec, out_dir=out_dir / f"row{i}")
        log.info("row %d/%d %s ...", i, len(rows), row_spec(spec))
        row = run_row(spec)
        out["rows"].append(row)
        log.info("row %d/%d: %s", i, len(rows), _summary(row))
        (out_dir / "result.json").write_text(json.dumps(out, indent=2))  # kept after every row
    out["markdown"] = matrix_table(out)
    try:
        out["plot"] = plot_matrix(out, out_dir / "impair.png")
    except (ImportError, OSError) as exc:
        log.warning("no plot: %s", exc)
    (out_dir / "result.json").write_text(json.dumps(out, indent=2))
    return out


def _summary(row: dict[str, Any]) -> str:
    r = row["result"]
    if row["kind"] == "partition":
        return f"supervisor brake after {_fmt(r['supervisor_brake_after_s'])} s, resumed {r['resumed']}"
    f = r.get("fault") or {}
    return (
        f"completed {r['completed']}, RMSE {_fmt(r['goal_rmse_m'], '.4f')} m, false brakes "
        f"{r['false_brakes']}, reaction {_fmt(f.get('reaction_robot_s'))} s, load "
        f"{row['load_before']} -> {row['load_after']}"
    )


def _fmt(value: Any, spec: str = ".2f") -> str:
    return (
        "-"
        if value is None or (isinstance(value, float) and not math.isfinite(value))
        else format(value, spec)
    )


def _lost(relay: dict[str, Any]) -> str:
    if not relay or relay.get("mode") != "udp":
        return "-"
    up, down = relay["up"], relay["down"]
    n_up, n_down = up["chunks"] + up["dropped"], down["chunks"] + down["dropped"]
    return f"{up['lost']}/{n_up} up, {down['lost']}/{n_down} down"


def matrix_table(result: dict[str, Any]) -> str:
    """The matrix as markdown: one table of the mission rows, one of the partition rows."""
    from services.cli import markdown_table

    mission, partition = [], []
    for i, row in enumerate(result["rows"], 1):
        r = row["result"]
        name = [i, row["link"], row["impairment"], row["profile"]]
        if row["kind"] == "partition":
            partition.append(
                [
                    *name,
                    _fmt(r["supervisor_brake_after_s"]),
                    r["supervisor_reason"] or "-",
                    _fmt(r["drive_zero_after_s"]),
                    _fmt(r["rest_after_s"]),
                    _fmt(r["distance_m"], ".3f"),
                    "yes" if r["latched_after_heal"] and r["stayed_at_rest"] else "no",
                    "yes" if r["resumed"] else "no",
                    f"{row['load_before']} / {row['load_after']}",
                    "; ".join(r["notes"]),
                ]
            )
            continue
        f = r.get("fault") or {}
        mission.append(
            [
                *name,
                f"{'yes' if r['completed'] else 'no'} ({r['goals_done']}/{row['goals']})",
                _fmt(r["goal_rmse_m"], ".4f"),
                f"{r['false_brakes']} ({r['brakes_before_fault']} + "
                f"{r['actuator_stale_episodes_before_fault']})",
                f"{_fmt(f.get('reaction_robot_s'))} {f.get('brake_reason') or ''}".strip() if f else "-",
                _fmt(f.get("zero_drive_after_wall_s")) if f else "-",
                f"{_fmt(r['pose_to_command_p50_ms'], '.1f')} / {_fmt(r['pose_to_command_p99_ms'], '.1f')}",
                _lost(r["relay"]),
                _fmt(r.get("loop_ready_wall_s"), ".1f"),
                f"{row['load_before']} / {row['load_after']}",
                "; ".join([*r["notes"], *(f.get("notes") or [])]),
            ]
        )
    parts = []
    if mission:
        parts.append(
            markdown_table(
                [
                    "row",
                    "link",
                    "impairment",
                    "profile",
                    "completed (goals)",
                    "goal RMSE (m)",
                    "false brakes (supervisor + actuator stale)",
                    "fault to BRAKE (robot s)",
                    "injection to zero drive (wall s)",
                    "pose to command p50 / p99 (ms)",
                    "relay lost datagrams",
                    "loop closed after (wall s)",
                    "load before / after",
                    "notes",
                ],
                mission,
            )
        )
    if partition:
        parts.append(
            markdown_table(
                [
                    "row",
                    "link",
                    "impairment",
                    "profile",
                    "supervisor BRAKE after (robot s)",
                    "reason",
                    "zero drive after (robot s)",
                    "rest after (robot s)",
                    "path after (m)",
                    "latched until ack",
                    "resumed",
                    "load before / after",
                    "notes",
                ],
                partition,
            )
        )
    first = result["rows"][0] if result["rows"] else {}
    head = (
        f"speed {first.get('speed')}, seed {first.get('seed')}, first {first.get('goals')} "
        f"{first.get('terrain')} goals, localization {first.get('localization')}, "
        f"planner {first.get('planner')}\n\n"
    )
    return head + "\n\n".join(parts)


def plot_matrix(result: dict[str, Any], path: Path) -> str:
    """A PNG of the mission rows: goal RMSE, false brakes, fault-to-BRAKE and injection-to-zero-drive."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(i, r) for i, r in enumerate(result["rows"], 1) if r["kind"] == "mission"]
    labels = [
        f"{i}: {r['link']} {r['impairment']}"[:40] + (f" [{r['profile']}]" if r["profile"] != "paper" else "")
        for i, r in rows
    ]

    def values(get: Callable[[dict[str, Any]], Any]) -> list[float]:
        out = []
        for _, r in rows:
            v = get(r["result"])
            out.append(float(v) if isinstance(v, int | float) and math.isfinite(v) else math.nan)
        return out

    panels = [
        ("goal RMSE (m)", values(lambda r: r["goal_rmse_m"])),
        ("false brakes (supervisor + actuator stale)", values(lambda r: r["false_brakes"])),
        (
            "fault to supervisor BRAKE (robot s)",
            values(lambda r: (r.get("fault") or {}).get("reaction_robot_s")),
        ),
        (
            "injection to zero drive (wall s)",
            values(lambda r: (r.get("fault") or {}).get("zero_drive_after_wall_s")),
        ),
    ]
    fig, axes = plt.subplots(len(panels), 1, figsize=(10, 2.2 * len(panels) + 1.5), sharex=True)
    x = list(range(len(rows)))
    for ax, (title, ys) in zip(axes, panels, strict=True):
        ax.bar(
            x,
            [0.0 if math.isnan(y) else y for y in ys],
            color=["tab:gray" if math.isnan(y) else "tab:blue" for y in ys],
        )
        for xi, y in zip(x, ys, strict=True):
            ax.annotate(
                "n/a" if math.isnan(y) else f"{y:.3g}",
                (xi, 0.0 if math.isnan(y) else y),
                ha="center",
                va="bottom",
                fontsize=7,
            )
        ax.set_ylabel(title, fontsize=8)
        ax.grid(True, axis="y", alpha=0.3)
    axes[-1].set_xticks(x)
    axes[-1].set_xticklabels(labels, rotation=30, ha="right", fontsize=7)
    first = rows[0][1] if rows else {}
    fig.suptitle(
        f"impaired compute links: speed {first.get('speed')}, seed {first.get('seed')}, "
        f"first {first.get('goals')} goals, stand-in localization, planner {first.get('planner')}",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m services.experiments.impair",
        description="One row of the impairment table: the compute links of a stand-in stack behind a relay.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("--delay-ms", type=float, default=10.0, help="one-way delay per direction")
    ap.add_argument("--jitter-ms", type=float, default=0.0, help="extra uniform delay in [0, jitter)")
    ap.add_argument("--bandwidth-bps", type=float, default=None, help="cap in bytes/s per direction")
    ap.add_argument("--udp", action="store_true", help="Zenoh over UDP on the compute links")
    ap.add_argument("--loss", type=float, default=0.0, help="drop probability per datagram (needs --udp)")
    ap.add_argument("--goals", type=int, default=2, help="the first N goals of the asphalt sequence")
    ap.add_argument("--speed", type=float, default=2.0, help="robot seconds per wall second")
    ap.add_argument("--seed", type=int, default=0, help="simulation and relay seed")
    ap.add_argument("--profile", default="paper", help="parameter profile of every service")
    ap.add_argument(
        "--fault", default="none", help="pose fault injected after the last goal (pose_jump, ...; none)"
    )
    ap.add_argument("--out-dir", type=Path, default=Path("runs/impair"), help="logs of each stack")
    ap.add_argument("--partition", action="store_true", help="the partition scenario instead of a mission")
    ap.add_argument("--partition-s", type=float, default=6.0, help="robot seconds the partition lasts")
    a = ap.parse_args(argv)
    spec = ImpairSpec(
        delay_ms=a.delay_ms,
        jitter_ms=a.jitter_ms,
        bandwidth_bps=a.bandwidth_bps,
        udp=a.udp,
        loss=a.loss,
        goals=a.goals,
        speed=a.speed,
        seed=a.seed,
        profile=a.profile,
        fault=None if a.fault == "none" else a.fault,
        out_dir=a.out_dir,
        partition=a.partition,
        partition_s=a.partition_s,
    )
    try:
        check_spec(spec)
    except RowSpecError as exc:
        ap.error(str(exc))
    result: Any = run_partition(spec) if a.partition else run_impaired(spec)
    sys.stdout.write(json.dumps(finite(asdict(result)), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
