"""One process simulating several robots: ``goalreach up --robots N --shared-simulator``.

The simulator stands in for N robots' hardware, which on a real fleet is N separate machines; running each
simulated robot in its own process costs the fleet's host one Python process, one pacing thread and one
Zenoh link per robot, each woken 100 times a second. Measured on this 2-core machine with a raw Zenoh loop
(README "A fleet"): 10 processes each putting one 300-byte key at 100 Hz, and 10 echo processes, cost
0.69 cores (router 0.21, putters 0.25); one process putting all 10 keys each period cost 0.30 (router
0.07, putter 0.06): the puts of one period meet in the link's queue and leave as one batch.

What stays per robot, exactly as in its own process (:class:`services.robot.node.RobotNode`): its world
(``seed + index``, the launcher's seeds for separate processes, so the physics is the same either way),
its keys ``goalreach/<id>/...``, its liveliness token, its lock, its 0.2 s command watchdog, its wheel
faults, its replay windows and stamp checks, its epoch. Nothing one robot receives reaches another. What is
shared: the process (if it dies every robot's hardware stops answering, and each actuator's staleness
guard and supervisor brake, as for a dead robot process), the pacing thread (a late period is late for
every robot), and, without per-robot credentials, the Zenoh session. That one session puts a frame's
wheel states, truths and clocks of every robot in one burst, so its puts are batched (not express): as
express puts, each its own batch, those past the link queue's 16 batches waited 1 ms and were dropped
(measured at 10 robots: 18 skipped evaluations, all on r7-r10, the last robots of each tick).

Secure deployments (``up --secure --robots ... --shared-simulator``): each robot's bus opens its own
session with its own identity (``GOALREACH_SIM_ZENOH_CONFIGS=r1=PATH,r2=PATH``, written by the launcher
from ``goalreach deploy init``'s files), so the ACL is unchanged: robot r1's credentials still put only r1's
wheel states. No identity may put another robot's keys.

The flight recorder writes each robot's files to ``<GOALREACH_RECORD_DIR>/<robot_id>/`` (the file names are
the service's, so robots must not share a folder), and metrics export one registry with every robot's
counters, labelled by robot id.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable, Mapping, Sequence
from contextlib import ExitStack
from pathlib import Path

import zenoh

from services.robot.core import SimRobot
from services.robot.node import RobotNode, run_realtime
from shared.bus import Bus, BusStats, Recorder, open_session
from shared.exitcodes import ExitCode
from shared.gcwatch import GcWatch, freeze_startup
from shared.keys import check_id
from shared.metrics import MetricsExporter, MetricsSettings, service_registry
from shared.priority import apply_nice
from shared.runtime import record_format, setup_logging, stop_event_on_signals
from shared.settings import Settings, SettingsError

log = logging.getLogger(__name__)

ENV_CONFIGS = "GOALREACH_SIM_ZENOH_CONFIGS"  # services.launcher.SIM_CONFIGS_ENV
SERVICE = "robot"


def parse_robot_ids(text: str) -> list[str]:
    """``"r1,r2"`` -> ``["r1", "r2"]``: distinct, valid key segments, at least one."""
    ids = [r.strip() for r in text.split(",") if r.strip()]
    try:
        ids = [check_id(r, "robot id") for r in ids]
    except ValueError as exc:
        raise SettingsError(str(exc)) from exc
    if not ids or len(set(ids)) != len(ids):
        raise SettingsError(f"simulated robots {text!r}: give distinct robot ids, comma-separated")
    return ids


def parse_configs(text: str, robots: Sequence[str]) -> dict[str, Path]:
    """``"r1=/a.json5,r2=/b.json5"`` -> per-robot Zenoh config files; every robot needs one when any has."""
    out: dict[str, Path] = {}
    for item in (i.strip() for i in text.split(",")):
        if not item:
            continue
        rid, sep, path = item.partition("=")
        if not sep or not path.strip():
            raise SettingsError(f"{ENV_CONFIGS}: {item!r} is not ROBOT=PATH")
        out[rid.strip()] = Path(path.strip())
    unknown = sorted(set(out) - set(robots))
    missing = [r for r in robots if r not in out]
    if out and (unknown or missing):
        raise SettingsError(
            f"{ENV_CONFIGS}: one config per simulated robot "
            f"(missing: {', '.join(missing) or '-'}; not simulated here: {', '.join(unknown) or '-'})"
        )
    for rid, config in out.items():
        if not config.is_file():
            raise SettingsError(f"{ENV_CONFIGS}: {rid}'s config {config} is not a file")
    return out


def robot_settings(settings: Settings, robots: Sequence[str], configs: Mapping[str, Path]) -> list[Settings]:
    """Each robot's settings: its id, ``seed + index`` (as the launcher gives separate processes), its own
    record folder, and its own Zenoh config when one is given."""
    out = []
    for i, rid in enumerate(robots):
        updates: dict[str, object] = {"robot_id": rid, "seed": settings.seed + i}
        if settings.record.directory is not None:
            updates["record"] = {"directory": str(settings.record.directory / rid)}
        if rid in configs:
            updates["bus"] = {"config_file": str(configs[rid])}
        out.append(settings.with_updates(**updates))
    return out


def serve_fleet(
    settings: Settings,
    robots: Sequence[str],
    pose: tuple[float, float, float],
    wait_for: set[str],
    configs: Mapping[str, Path] | None = None,
) -> int:
    """Simulate ``robots`` in this process until SIGINT/SIGTERM (``shared.runtime.serve`` for several)."""
    setup_logging(settings.log_level, SERVICE)
    stop = stop_event_on_signals()
    try:
        metrics = MetricsSettings.from_env(os.environ)
        fmt = record_format(os.environ)
        apply_nice(os.environ, log)  # before the sessions' threads start: they inherit it
        per_robot = robot_settings(settings, robots, configs or {})
    except SettingsError as exc:
        log.error("%s", exc)
        return ExitCode.BAD_INPUT
    try:
        with ExitStack() as stack:
            shared: zenoh.Session | None = None
            nodes: list[RobotNode] = []
            for own in per_robot:
                if configs:
                    session = stack.enter_context(open_session(own.bus))
                else:
                    if shared is None:
                        shared = stack.enter_context(open_session(settings.bus))
                    session = shared
                recorder = Recorder.from_settings(own.record, SERVICE, fmt)
                # One session for every robot puts a frame's 3 N messages at once: batched, not express,
                # or those past the link queue's 16 batches are dropped (shared.bus.Bus, express).
                bus = Bus(session, own.robot_id, SERVICE, recorder, express=bool(configs))
                stack.callback(bus.close)
                robot = SimRobot(terrain=own.terrain)
                robot.reset(seed=own.seed, pose=pose)
                nodes.append(RobotNode(bus, own, robot, wait_for))
            buses = [n.bus for n in nodes]
            registry = service_registry(
                _stats_of(buses[0]),
                SERVICE,
                buses[0].robot_id,
                settings.clock.mode,
                more=[(_stats_of(b), b.robot_id) for b in buses[1:]],
            )
            with MetricsExporter(registry, SERVICE, metrics):
                freeze_startup()
                log.info(
                    "robot simulator up for robots %s (%s clock, %s)",
                    ", ".join(robots),
                    settings.clock.mode,
                    "a session each" if configs else "one session",
                )
                with GcWatch(log):
                    run_nodes(nodes, stop, settings)
    except zenoh.ZError as exc:
        log.error("cannot join the Zenoh network at %s: %s", ", ".join(settings.bus.connect), exc)
        return ExitCode.BUS_UNREACHABLE
    log.info("robot simulator stopped")
    return ExitCode.OK


def _stats_of(bus: Bus) -> Callable[[], BusStats]:
    return lambda: bus.stats


def run_nodes(nodes: Sequence[RobotNode], stop: threading.Event, settings: Settings) -> None:
    """Real time: one pacing thread ticks every robot (:func:`run_realtime`). Lockstep: each robot's time
    advances on its own controller's answers (in the Zenoh callbacks), so each gets the lockstep loop of
    its own process, in a thread of this one; a slow robot holds back only its own time."""
    if settings.clock.mode != "lockstep":
        run_realtime(list(nodes), stop, settings.clock.speed)
        return
    threads = [
        threading.Thread(target=node.run, args=(stop,), name=f"lockstep-{node.bus.robot_id}", daemon=True)
        for node in nodes
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
