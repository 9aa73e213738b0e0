"""Run a goal sequence with every service as a separate process over a real router, in lockstep.

The runner starts a Zenoh router on a free loopback port and the robot, localization, planner, actuator and
supervisor services (lockstep clock, peer mode so the processes talk over direct links after meeting at the
router). This process plays the mission role: it hands the supervisor the goal sequence and arms the fault
(the target service fires it on arrival at the chosen goal, in robot time), then holds the ``mission``
liveliness token, which starts robot time. It follows goal events, transitions, fault events and the robot's
clock live, and stops when the mission completes, the robot rests at the safe site, or a limit hits. Poses,
ground truth, references and commands come from the services' own flight records (``<out>/record``,
:class:`shared.bus.Recorder`) once the run is over: a live subscriber on those 20 Hz streams put one more
link write on every hop of the lockstep critical path (measured: about 7 % of the wall time).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.actuator.progress import Progress
from services.launcher import ROBOT_SERVICES, ProcessGroup, start_stack
from services.planner.policy import DEFAULT_PLANNER_PROFILE, planner_profile
from shared.bus import AliveSet, Bus, Received, open_session, read_record
from shared.geometry import wrap_pi
from shared.keys import Topic
from shared.messages import (
    Clock,
    Command,
    Fault,
    FaultEvent,
    FaultKind,
    FaultTrigger,
    GoalEvent,
    GoalSpec,
    MissionGoal,
    Mode,
    Pose,
    Reason,
    Reference,
    SafeSite,
    Transition,
    Truth,
)
from shared.net import free_port
from shared.settings import Settings

log = logging.getLogger(__name__)
END_REASONS = {
    Reason.MISSION_COMPLETE,
    Reason.SAFE_SITE_REACHED,
    Reason.HOLDING,
    Reason.SAFE_RETURN_FAILED,
}
# With a fault armed, a completed mission is watched this long (robot time) for the fault's brake.
FAULT_WATCH_S = 10.0
# The streams read back from the services' flight records after the run.
RECORDED = (Topic.POSE, Topic.TRUTH, Topic.REFERENCE, Topic.COMMAND)


class ExperimentError(RuntimeError):
    """The experiment could not start or did not finish."""


@dataclass
class Spec:
    terrain: str
    goals: list[tuple[float, float]]
    seed: int = 0
    fault: str | None = None
    fault_goal: int | None = None  # 1-based
    fault_magnitude: float | None = None
    fault_duration_s: float | None = 0.25
    safe_site: tuple[float, float] = (0.0, 0.0)
    # The safe site's parking heading, rad (None: the paper's safe site, no turn; issue 11).
    park_heading_rad: float | None = None
    profile: str = "paper"
    max_robot_s: float | None = None
    # Wall-clock limit; None: 900 s with the stand-in, else 3 s per robot second of the robot-time budget
    # (the vision chain runs at about 1x here, and slower on a loaded machine; lockstep loses nothing by it).
    wall_timeout_s: float | None = None
    out_dir: Path | None = None
    zenoh_mode: str = "peer"
    timing: bool = False  # record put/receive times and add the per-hop breakdown to the result
    localization: str = "standin"  # stereo: the camera renders, the localization runs vision
    planner: str = "governed"  # shared.messages.PlannerChoice: the planner service's default
    vision_backend: str = "vo"  # stereo localization: vo (odometry) or slam (the SLAM back end)


@dataclass
class Record:
    """What the runner saw: events and the clock live, in arrival order; the 20 Hz streams (poses, truth,
    references, commands) read back from the flight records after the run, in stamp order."""

    goal_events: list[GoalEvent] = field(default_factory=list)
    transitions: list[Transition] = field(default_factory=list)
    fault_events: list[FaultEvent] = field(default_factory=list)
    poses: list[Pose] = field(default_factory=list)
    truths: list[Truth] = field(default_factory=list)
    commands: list[Command] = field(default_factory=list)
    references: list[Reference] = field(default_factory=list)
    clock_s: float = 0.0  # the robot's latest time
    done: threading.Event = field(default_factory=threading.Event)
    lock: threading.Lock = field(default_factory=threading.Lock)
    expect_fault: bool = False
    completed_at_s: float | None = None

    def on_message(self, item: Received) -> None:
        msg = item.msg
        with self.lock:
            if isinstance(msg, GoalEvent):
                self.goal_events.append(msg)
            elif isinstance(msg, Transition):
                self.transitions.append(msg)
                braked = any(t.to_mode == Mode.BRAKE for t in self.transitions)
                if msg.reason == Reason.MISSION_COMPLETE and self.expect_fault and not braked:
                    self.completed_at_s = msg.stamp_s  # keep watching: the fault may come at the last goal
                elif msg.reason in END_REASONS:
                    self.done.set()
            elif isinstance(msg, FaultEvent):
                self.fault_events.append(msg)
            elif isinstance(msg, Clock):
                self.clock_s = max(self.clock_s, msg.stamp_s)
                done_at = self.completed_at_s
                watched = done_at is not None and msg.stamp_s > done_at + FAULT_WATCH_S
                # After a brake the run ends with the safe return (END_REASONS), however long it takes.
                if watched and not any(t.to_mode == Mode.BRAKE for t in self.transitions):
                    self.done.set()

    def load_streams(self, directory: Path) -> None:
        """Poses, truth, references and commands from the services' flight records, in publish order."""
        streams: dict[type, list[Any]] = {
            Pose: self.poses,
            Truth: self.truths,
            Reference: self.references,
            Command: self.commands,
        }
        for path in sorted(directory.glob("*.jsonl")):
            for _topic, msg in read_record(path):
                target = streams.get(type(msg))
                if target is not None:
                    target.append(msg)
        for stream in streams.values():
            stream.sort(key=lambda m: m.stamp_s)


def run_experiment(spec: Spec) -> dict[str, Any]:
    """Run one experiment; return the result dictionary (see :func:`summarize`)."""
    if spec.fault is not None:
        FaultKind(spec.fault)  # raises on an unknown kind
        if spec.fault_goal is None or not 1 <= spec.fault_goal <= len(spec.goals):
            raise ExperimentError(f"--fault-goal must be between 1 and {len(spec.goals)}")
    suffix = "" if spec.localization == "standin" else f"-{spec.localization}"
    suffix += "" if spec.planner == "governed" else f"-{spec.planner}"
    suffix += "-slam" if spec.localization == "stereo" and spec.vision_backend == "slam" else ""
    suffix += "" if spec.park_heading_rad is None else "-park"
    out_dir = spec.out_dir or Path("runs") / f"experiment-{spec.terrain}-seed{spec.seed}{suffix}"
    out_dir.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    record_dir = out_dir / "record"
    for stale in [*record_dir.glob("*.jsonl"), *record_dir.glob("*.timing.tsv")]:
        stale.unlink()  # the recorders append; a reused directory starts empty
    state_dir = out_dir / "state"
    for stale in state_dir.glob("*/supervisor.json"):
        stale.unlink()  # a fresh run: no latch from an earlier one
    # The stand-in localization needs no camera.
    stack = tuple(s for s in ROBOT_SERVICES if s != "camera" or spec.localization != "standin")
    settings = Settings().with_updates(
        localization=spec.localization,
        planner=spec.planner,
        state_dir=str(state_dir),
        bus={"mode": spec.zenoh_mode, "connect": [endpoint]},
        clock={"mode": "lockstep", "lockstep_timeout_s": 2.0},
        terrain=spec.terrain,
        seed=spec.seed,
        profile=spec.profile,
        log_level="INFO",
        record={"directory": str(record_dir), "topics": [t.value for t in RECORDED], "timing": spec.timing},
    )
    # The runner is its own bus identity (services/deploy/acl.py "experiments"), not the mission service.
    wait_for = ",".join((*stack[1:], "experiments"))
    group = ProcessGroup()
    record = Record(expect_fault=spec.fault is not None)
    mission_id = f"exp-{spec.terrain}-{spec.seed}"
    # Robot-time budget: a leg of the field sequences takes 50-60 s on asphalt and up to 120 s on soft soil,
    # where slow turns in place mostly slip (measured; README, "Closed loop"), plus the return.
    max_robot_s = spec.max_robot_s or 120.0 + 150.0 * (len(spec.goals) + 1)
    try:
        start_stack(
            settings,
            group,
            router_listen=endpoint,
            services=stack,
            service_args={
                "robot": ["--wait-for", wait_for],
                "localization": ["--backend", spec.vision_backend],
            },
            log_dir=str(out_dir),
        )
        with open_session(settings.bus) as session:
            bus = Bus(session, settings.robot_id, "experiments")
            bus.subscribe(Topic.GOAL_EVENT, record.on_message)
            bus.subscribe(Topic.TRANSITION, record.on_message)
            bus.subscribe(Topic.FAULT_EVENT, record.on_message)
            bus.subscribe(Topic.CLOCK, record.on_message)
            alive = AliveSet()
            bus.watch_alive(alive.update)
            if not alive.wait_for(settings.robot_id, set(stack), 60.0):
                missing = set(stack) - alive.services(settings.robot_id)
                raise ExperimentError(
                    f"services did not come up: {', '.join(sorted(missing))} (logs in {out_dir})"
                )
            time.sleep(0.5)  # the supervisor's first state reaches the planner
            bus.publisher(Topic.MISSION_GOAL).put(
                MissionGoal(
                    stamp_s=0.0,
                    mission_id=mission_id,
                    goals=[GoalSpec(x=x, y=y) for x, y in spec.goals],
                    safe_site=SafeSite(
                        x=spec.safe_site[0], y=spec.safe_site[1], heading_rad=spec.park_heading_rad
                    ),
                )
            )
            if spec.fault is not None and spec.fault_goal is not None:
                bus.publisher(Topic.FAULT).put(
                    Fault(
                        stamp_s=0.0,
                        fault_id=f"{spec.fault}-at-goal-{spec.fault_goal}",
                        kind=FaultKind(spec.fault),
                        magnitude=spec.fault_magnitude,
                        duration_s=spec.fault_duration_s,
                        trigger=FaultTrigger(type="at_goal", goal_index=spec.fault_goal - 1),
                    )
                )
            time.sleep(0.3)  # let the mission and the armed fault land before time starts
            started = time.monotonic()
            bus.declare_alive()
            wall_limit = spec.wall_timeout_s or (
                900.0 if spec.localization == "standin" else max(900.0, 3.0 * max_robot_s)
            )
            deadline = started + wall_limit
            # Per goal reached or aborted, on stderr: a run takes minutes, its result comes at the end.
            bar = Progress(f"experiment {spec.terrain}", len(spec.goals) + 1, unit="goal")
            while not record.done.wait(0.5):
                bar.update(len({e.goal_index for e in record.goal_events if e.mission_id == mission_id}))
                now = time.monotonic()
                last = record.clock_s
                if now > deadline or last > max_robot_s:
                    log.warning(
                        "experiment stopped at the limit (robot %.1f s, wall %.1f s)", last, now - started
                    )
                    break
                exited = group.first_exited()
                if exited is not None:
                    raise ExperimentError(f"{exited[0]} exited with code {exited[1]} (logs in {out_dir})")
            wall_s = time.monotonic() - started
            bar.update(len({e.goal_index for e in record.goal_events if e.mission_id == mission_id}))
            bar.close()
            time.sleep(0.2)
            bus.close()
    finally:
        group.stop()
    record.load_streams(record_dir)
    result = summarize(spec, record, wall_s, mission_id)
    result["out_dir"] = str(out_dir)
    if spec.timing:
        from services.experiments.timing import hop_breakdown

        result["timing"] = hop_breakdown(record_dir)
    try:
        from services.experiments.plots import plot_experiment

        result["plots"] = plot_experiment(spec, record, out_dir)
    except ImportError:  # matplotlib is a core dependency; keep the numbers even if plotting breaks
        log.exception("plotting failed")
    return result


def _truth_at(record: Record, stamp_s: float) -> Truth | None:
    return _at(record.truths, stamp_s)


def _at(stream: list[Any], stamp_s: float) -> Any:
    """The last message of a stamp-ordered stream at or before ``stamp_s`` (None: none)."""
    best = None
    for t in stream:
        if t.stamp_s <= stamp_s + 1e-9:
            best = t
        else:
            break
    return best


def summarize(spec: Spec, record: Record, wall_s: float, mission_id: str) -> dict[str, Any]:
    """The experiment's result in the shape of ``goalreach experiment run --json``."""
    reached = {
        e.goal_index: e for e in record.goal_events if e.status == "reached" and e.mission_id == mission_id
    }
    aborted = {
        e.goal_index: e for e in record.goal_events if e.status == "aborted" and e.mission_id == mission_id
    }
    goals: list[dict[str, Any]] = []
    errors = []
    truth_errors = []
    for i, (gx, gy) in enumerate(spec.goals):
        ev = reached.get(i)
        entry: dict[str, Any] = {"goal": [gx, gy], "final": None, "error_m": None, "status": "pending"}
        if ev is not None:
            truth = _truth_at(record, ev.stamp_s)
            entry.update(
                final=[ev.final.x, ev.final.y], error_m=ev.error_m, status="reached", reached_at_s=ev.stamp_s
            )
            errors.append(ev.error_m)
            if truth is not None:
                entry["final_truth"] = [truth.x_m, truth.y_m]
                entry["error_truth_m"] = math.hypot(truth.x_m - gx, truth.y_m - gy)
                truth_errors.append(entry["error_truth_m"])
        elif i in aborted:
            entry["status"] = "aborted"
        goals.append(entry)
    safe_return: dict[str, Any] | None = None
    safe = reached.get(-1)
    if safe is not None:
        truth = _truth_at(record, safe.stamp_s)
        safe_return = {
            "final": [safe.final.x, safe.final.y],
            "error_m": safe.error_m,
            "reached_at_s": safe.stamp_s,
        }
        errors.append(safe.error_m)
        if spec.park_heading_rad is not None:
            pose = _at(record.poses, safe.stamp_s)
            safe_return["heading_rad"] = spec.park_heading_rad
            if pose is not None:
                safe_return["final_theta_rad"] = pose.theta_rad
                safe_return["heading_error_rad"] = abs(wrap_pi(pose.theta_rad - spec.park_heading_rad))
            if truth is not None:
                safe_return["heading_error_truth_rad"] = abs(wrap_pi(truth.theta_rad - spec.park_heading_rad))
        if truth is not None:
            safe_return["final_truth"] = [truth.x_m, truth.y_m]
            safe_return["error_truth_m"] = math.hypot(
                truth.x_m - spec.safe_site[0], truth.y_m - spec.safe_site[1]
            )
            truth_errors.append(safe_return["error_truth_m"])
    modes = [
        {
            "t_s": t.stamp_s,
            "from": t.from_mode.value,
            "to": t.to_mode.value,
            "reason": t.reason,
            "detail": t.detail,
        }
        for t in record.transitions
        if t.mission_id in (mission_id, "")
    ]
    fault: dict[str, Any] | None = None
    if spec.fault is not None:
        applied = [e for e in record.fault_events if e.action == "applied"]
        injected = applied[0].stamp_s if applied else None
        brakes = [
            t
            for t in record.transitions
            if t.to_mode == Mode.BRAKE and injected is not None and t.stamp_s >= injected - 1e-9
        ]
        detected = brakes[0].stamp_s if brakes else None
        fault = {
            "kind": spec.fault,
            "goal": spec.fault_goal,
            "injected_at_s": injected,
            "detected_at_s": detected,
            "detection_delay_s": (detected - injected)
            if detected is not None and injected is not None
            else None,
            "detected_reason": brakes[0].reason if brakes else None,
            "modes": modes,
        }
    # Robot time of the run's end, deterministic in lockstep: the last ending transition (the safe site
    # reached after a fault on the last goal comes after mission_complete), else the last frame seen.
    ends = [m["t_s"] for m in modes if m["reason"] in END_REASONS]
    robot_s = float(ends[-1]) if ends else (record.truths[-1].stamp_s if record.truths else 0.0)
    brakes_any = [m for m in modes if m["to"] == "BRAKE"]
    return {
        "terrain": spec.terrain,
        "seed": spec.seed,
        "profile": spec.profile,
        # The planner the service ran, named so no figure is mislabelled as the paper's (a system profile
        # that changes the planner runs its own table: services/planner/__main__.py).
        "planner": spec.planner
        if planner_profile(None, spec.profile) == DEFAULT_PLANNER_PROFILE
        else f"{spec.profile} table",
        "localization": spec.localization,
        "vision_backend": spec.vision_backend if spec.localization == "stereo" else None,
        "goals": goals,
        "rmse_m": math.sqrt(sum(e * e for e in errors) / len(errors)) if errors else None,
        "rmse_truth_m": math.sqrt(sum(e * e for e in truth_errors) / len(truth_errors))
        if truth_errors
        else None,
        "fault": fault,
        "safe_return": safe_return,
        "brakes": len(brakes_any),
        "modes": modes,
        "completed": any(m["reason"] in END_REASONS for m in modes),
        "robot_s": robot_s,
        "wall_s": wall_s,
        "speedup": robot_s / wall_s if wall_s > 0 else None,
    }


def field_table(result: dict[str, Any], paper: Any) -> str:
    """A markdown table in the shape of the paper's tables 7 and 8, with the paper's finals beside ours."""
    lines = [
        "| Goal | Goal (x_g, y_g) | Final (x, y), ours | error (m) | Final (x, y), paper |",
        "|---|---|---|---|---|",
    ]
    finals = list(paper.paper_finals)
    for i, g in enumerate(result["goals"]):
        label = f"{i + 1}" + (
            ": fault injection" if result["fault"] and i + 1 == result["fault"]["goal"] else ""
        )
        ours = f"({g['final'][0]:.3f}, {g['final'][1]:.3f})" if g["final"] else g["status"]
        err = f"{g['error_m']:.4f}" if g["error_m"] is not None else "-"
        theirs = f"({finals[i][0]:.3f}, {finals[i][1]:.3f})" if i < len(finals) - 1 else "-"
        lines.append(f"| {label} | ({g['goal'][0]:.3f}, {g['goal'][1]:.3f}) | {ours} | {err} | {theirs} |")
    sr = result["safe_return"]
    ours = f"({sr['final'][0]:.3f}, {sr['final'][1]:.3f})" if sr else "not reached"
    err = f"{sr['error_m']:.4f}" if sr else "-"
    lines.append(
        f"| {len(result['goals']) + 1}: safe area | (0.000, 0.000) | {ours} | {err} | "
        f"({finals[-1][0]:.3f}, {finals[-1][1]:.3f}) |"
    )
    rmse = result["rmse_m"]
    lines.append(
        f"| **RMSE** | | **{rmse:.4f} m** | | **{paper.paper_rmse_m} m** |"
        if rmse is not None
        else "| **RMSE** | | - | | |"
    )
    return "\n".join(lines)
