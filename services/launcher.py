"""``goalreach up``: the router and every service as separate processes, stopped together.

Children are started with the launcher's settings in their environment and with a parent-death signal, so
they die with the launcher even if it is killed outright; on Ctrl-C or SIGTERM the launcher sends SIGTERM to
each child, waits, and kills whatever is left. No orphan survives.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from shared.priority import CONTROL_PROCESSES, ENV_CONTROL_NICE, ENV_NICE, parse_nice
from shared.runtime import die_with_parent, stop_event_on_signals
from shared.settings import Settings, SettingsError

log = logging.getLogger(__name__)

# Start order: the robot owns time, the supervisor must see the others' tokens appear.
SERVICE_ORDER = ("robot", "camera", "localization", "planner", "actuator", "supervisor", "mission")


class LaunchError(RuntimeError):
    """A process that could not be started or a router that never came up."""


def module_exists(name: str) -> bool:
    """Whether ``name`` can be imported (without importing it); False when a parent package is missing."""
    try:
        return importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:
        return False


def available_services() -> list[str]:
    """The services of :data:`SERVICE_ORDER` that exist in this installation."""
    return [name for name in SERVICE_ORDER if module_exists(f"services.{name}.__main__")]


def endpoint_host_port(endpoint: str) -> tuple[str, int]:
    """``tcp/127.0.0.1:7447`` -> ("127.0.0.1", 7447)."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if proto not in ("tcp", "tls", "udp") or not host or not port.isdigit():
        raise LaunchError(f"cannot read host and port from endpoint {endpoint!r}")
    return host.strip("[]"), int(port)


def wait_port(host: str, port: int, timeout_s: float) -> None:
    """Block until a TCP port accepts connections."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError as exc:
            if time.monotonic() > deadline:
                raise LaunchError(f"nothing listens on {host}:{port} after {timeout_s:.0f} s") from exc
            time.sleep(0.05)


@dataclass
class ProcessGroup:
    """Child processes started and stopped together."""

    procs: list[tuple[str, subprocess.Popen[bytes]]] = field(default_factory=list)

    def start(
        self, name: str, argv: Sequence[str], env: Mapping[str, str], log_path: str | None = None
    ) -> subprocess.Popen[bytes]:
        """Start a child; its stdout and stderr go to ``log_path`` when given, else to ours."""
        out = open(log_path, "ab") if log_path else None  # noqa: SIM115 - the child owns it from here
        try:
            proc = subprocess.Popen(
                list(argv), env=dict(env), preexec_fn=die_with_parent, stdout=out, stderr=out
            )
        finally:
            if out is not None:
                out.close()
        self.procs.append((name, proc))
        log.info("started %s (pid %d)", name, proc.pid)
        return proc

    def pids(self) -> list[int]:
        return [p.pid for _, p in self.procs]

    def first_exited(self) -> tuple[str, int] | None:
        for name, proc in self.procs:
            code = proc.poll()
            if code is not None:
                return name, code
        return None

    def stop(self, timeout_s: float = 8.0) -> None:
        """SIGTERM every child (services first, router last), wait, then SIGKILL the rest."""
        for _, proc in reversed(self.procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for name, proc in reversed(self.procs):
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop in time; killing it", name)
                proc.kill()
                proc.wait()


def service_argv(name: str, args: Sequence[str] = ()) -> list[str]:
    return [sys.executable, "-m", f"services.{name}", *args]


# Services that run once for a whole fleet (``goalreach up --robots``); every other one runs once per robot.
FLEET_WIDE = ("mission",)
# Services that run once per robot, in start order.
ROBOT_SERVICES = tuple(name for name in SERVICE_ORDER if name not in FLEET_WIDE)
MAX_ROBOTS = 256
# The robots of the one simulator process of ``up --robots N --shared-simulator`` (services/robot).
SIM_ROBOTS_ENV = "GOALREACH_SIM_ROBOTS"
SIM_CONFIGS_ENV = "GOALREACH_SIM_ZENOH_CONFIGS"


def parse_robots(spec: str) -> list[str]:
    """``"3"`` -> ``["r1", "r2", "r3"]``; ``"r1,west-2"`` -> those ids, each a valid key segment, once."""
    from shared.keys import check_id

    text = spec.strip()
    if text.isdigit():
        n = int(text)
        if not 1 <= n <= MAX_ROBOTS:
            raise LaunchError(f"--robots {n}: between 1 and {MAX_ROBOTS} robots")
        return [f"r{i}" for i in range(1, n + 1)]
    ids = [r.strip() for r in text.split(",") if r.strip()]
    try:
        ids = [check_id(r, "robot id") for r in ids]
    except ValueError as exc:
        raise LaunchError(str(exc)) from exc
    if not ids or len(set(ids)) != len(ids) or len(ids) > MAX_ROBOTS:
        raise LaunchError(f"--robots {spec!r}: give N or distinct robot ids, at most {MAX_ROBOTS}")
    return ids


def fleet_plan(
    settings: Settings, robots: Sequence[str], services: Sequence[str], shared_simulator: bool = False
) -> list[tuple[str, str, dict[str, str]]]:
    """``(process name, service, environment)`` of every process of a fleet, in start order.

    Per robot, each per-robot service is the process ``<service>.<robot_id>`` (the name of its identity in a
    secure deployment) with its own ``GOALREACH_ROBOT_ID``. Each robot is simulated in its own world, with
    its own map frame starting at the origin: simulated robots cannot collide (nothing couples their
    physics), and every mission's goals mean the same in each robot's frame, as they would for robots at
    different sites. The seed is ``seed + index`` so that the robots' sensor noise differs (r1 keeps the
    single-robot seed). The fleet-wide services (the mission service) come last and serve every robot
    (``GOALREACH_FLEET``), with the first robot as the default of today's API paths.

    With ``shared_simulator``, one process ``robot`` simulates every robot (``GOALREACH_SIM_ROBOTS``;
    :mod:`services.robot.fleet`, robot i again with ``seed + i``) instead of one ``robot.<id>`` each.
    """
    plan: list[tuple[str, str, dict[str, str]]] = []
    per_robot = [name for name in services if name not in FLEET_WIDE]
    if shared_simulator and "robot" in per_robot:
        per_robot.remove("robot")
        sim_env = {
            "GOALREACH_ROBOT_ID": robots[0],
            "GOALREACH_SEED": str(settings.seed),
            SIM_ROBOTS_ENV: ",".join(robots),
        }
        plan.append(("robot", "robot", sim_env))
    for i, rid in enumerate(robots):
        env = {"GOALREACH_ROBOT_ID": rid, "GOALREACH_SEED": str(settings.seed + i)}
        plan += [(f"{name}.{rid}", name, env) for name in per_robot]
    fleet_env = {"GOALREACH_ROBOT_ID": robots[0], "GOALREACH_FLEET": ",".join(robots)}
    plan += [(name, name, fleet_env) for name in services if name in FLEET_WIDE]
    return plan


def control_env(env: Mapping[str, str]) -> dict[str, str]:
    """``GOALREACH_NICE`` for the control processes from ``GOALREACH_CONTROL_NICE`` (``up --control-nice``).

    Empty when it is unset, or when ``GOALREACH_NICE`` is set already (then every process has that one).
    """
    value = env.get(ENV_CONTROL_NICE, "")
    if value.strip() == "" or env.get(ENV_NICE, "").strip() != "":
        return {}
    try:
        parse_nice(value)  # refuse a bad value here, not in every child
    except SettingsError as exc:
        raise LaunchError(str(exc).replace(ENV_NICE, ENV_CONTROL_NICE)) from exc
    return {ENV_NICE: value.strip()}


def start_stack(
    settings: Settings,
    group: ProcessGroup,
    *,
    router_listen: str | None,
    services: Sequence[str],
    service_args: Mapping[str, Sequence[str]] | None = None,
    extra_env: Mapping[str, str] | None = None,
    log_dir: str | None = None,
    router_args: Sequence[str] = (),
    service_env: Mapping[str, Mapping[str, str]] | None = None,
    robots: Sequence[str] | None = None,
    shared_simulator: bool = False,
) -> None:
    """Start a router (unless ``router_listen`` is None) and ``services`` into ``group``.

    With ``robots`` (``goalreach up --robots``), the per-robot services once per robot and the mission
    service once for all of them (:func:`fleet_plan`; ``shared_simulator``: one process simulates them all).

    With ``log_dir`` each process logs to ``<log_dir>/<name>.log`` instead of the terminal.
    ``router_args`` are added to the router's command line and ``service_env[name]`` to one service's
    environment (``goalreach up --secure``: the router's config, each service's own identity).
    """
    env = {**os.environ, **settings.to_env(), **(extra_env or {})}
    control = control_env(env)

    def log_path(name: str) -> str | None:
        return os.path.join(log_dir, f"{name}.log") if log_dir else None

    if router_listen is not None:
        group.start(
            "router",
            service_argv(
                "router", ["--listen", router_listen, "--log-level", settings.log_level, *router_args]
            ),
            {**env, **control},
            log_path("router"),
        )
        host, port = endpoint_host_port(router_listen)
        wait_port(host, port, 15.0)
    if robots is not None:
        # A fleet: one stack per robot and one mission service (fleet_plan); service_env by process name.
        for proc_name, name, own in fleet_plan(settings, robots, services, shared_simulator):
            own_env = {**env, **own, **(control if name in CONTROL_PROCESSES else {})}
            own_env.update((service_env or {}).get(proc_name, {}))
            argv = service_argv(name, (service_args or {}).get(name, ()))
            group.start(proc_name, argv, own_env, log_path(proc_name))
        return
    for name in services:
        own_env = {**env, **(control if name in CONTROL_PROCESSES else {})}
        own_env.update((service_env or {}).get(name, {}))
        group.start(name, service_argv(name, (service_args or {}).get(name, ())), own_env, log_path(name))


def up(
    settings: Settings,
    *,
    router_listen: str | None,
    services: Sequence[str] | None = None,
    service_args: Mapping[str, Sequence[str]] | None = None,
    extra_env: Mapping[str, str] | None = None,
    ready: threading.Event | None = None,
    router_args: Sequence[str] = (),
    service_env: Mapping[str, Mapping[str, str]] | None = None,
    robots: Sequence[str] | None = None,
    shared_simulator: bool = False,
) -> int:
    """Run the stack in the foreground until Ctrl-C, SIGTERM or a child's exit; then stop everything."""
    stop = stop_event_on_signals(log, "stopping everything")  # the finally below stops the children
    group = ProcessGroup()
    names = list(services) if services is not None else available_services()
    code = 0
    try:
        start_stack(
            settings,
            group,
            router_listen=router_listen,
            services=names,
            service_args=service_args,
            extra_env=extra_env,
            router_args=router_args,
            service_env=service_env,
            robots=robots,
            shared_simulator=shared_simulator,
        )
        log.info(
            "up: %s%s (%s clock, speed %g)",
            ", ".join(["router"] * (router_listen is not None) + names),
            f" for robots {', '.join(robots)}" if robots is not None else "",
            settings.clock.mode,
            settings.clock.speed,
        )
        if ready is not None:
            ready.set()
        while not stop.wait(0.2):
            exited = group.first_exited()
            if exited is not None:
                log.error("%s exited with code %d; stopping everything", *exited)
                code = 1
                break
    except LaunchError as exc:
        log.error("%s", exc)
        code = 2
    finally:
        group.stop()
    return code


def secure_fleet_up(
    settings: Settings,
    directory: str | None,
    *,
    router_listen: str | None,
    services: Sequence[str],
    robots: Sequence[str],
    shared_simulator: bool = False,
) -> int:
    """``goalreach up --secure [DIR] --robots ...``: a fleet with every process under its own identity.

    As :func:`services.deploy.secure.secure_up` for one robot: the deployment of DIR (generated for all of
    ``robots`` when DIR is new or not given; an existing one must have identities for each), TLS endpoints,
    and ``GOALREACH_ZENOH_CONFIG`` per process: ``planner.r2`` runs as identity ``planner.r2``, the one
    mission service as ``mission`` (a fleet identity, allowed every robot's mission keys).
    """
    from datetime import datetime
    from pathlib import Path

    from services.deploy import acl
    from services.deploy.init import MANIFEST, DeployError, init, load
    from services.deploy.secure import tls_endpoint

    try:
        if not directory:
            path = Path("runs") / f"secure-{datetime.now().strftime('%Y%m%d-%H%M%S')}" / "deploy"
            dep = init(path, list(robots))
        elif (Path(directory) / MANIFEST).exists():
            dep = load(Path(directory))
        else:
            dep = init(Path(directory), list(robots))
        missing = [r for r in robots if r not in dep.robots]
        if missing:
            raise DeployError(f"{dep.directory} has no identities for robots {', '.join(missing)}")
        env: dict[str, dict[str, str]] = {}
        for proc_name, name, own in fleet_plan(settings, robots, services, shared_simulator):
            if SIM_ROBOTS_ENV in own:
                # The shared simulator opens one session per robot, each under that robot's own identity.
                configs = ",".join(f"{r}={dep.client_config(name, r)}" for r in robots)
                env[proc_name] = {SIM_CONFIGS_ENV: configs}
                continue
            rid = None if name in acl.FLEET_SERVICES else own["GOALREACH_ROBOT_ID"]
            env[proc_name] = {"GOALREACH_ZENOH_CONFIG": str(dep.client_config(name, rid))}
        connect = [tls_endpoint(ep) for ep in settings.bus.connect]
        listen = tls_endpoint(router_listen) if router_listen is not None else None
    except (DeployError, acl.ContractError, LaunchError, ValueError) as exc:
        log.error("up --secure: %s", exc)
        return 2
    if listen is not None:
        # The router certificate names localhost and 127.0.0.1, never the wildcard address.
        connect = [listen.replace("/0.0.0.0:", "/127.0.0.1:")]
    secured = settings.with_updates(bus={"connect": connect, "config_file": None})
    log.info("up --secure: deployment %s for robots %s", dep.directory, ", ".join(robots))
    return up(
        secured,
        router_listen=listen,
        services=services,
        router_args=["--config", str(dep.router_config())],
        service_env=env,
        robots=robots,
        shared_simulator=shared_simulator,
    )
