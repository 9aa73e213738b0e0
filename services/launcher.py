"""``goalreach up``: the router and every service as separate processes, stopped together.

Children are started with the launcher's settings in their environment and with a parent-death signal, so
they die with the launcher even if it is killed outright; on Ctrl-C or SIGTERM the launcher sends SIGTERM to
each child, waits, and kills whatever is left. No orphan survives.
"""

from __future__ import annotations

import ctypes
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

from shared.settings import Settings

log = logging.getLogger(__name__)

# Start order: the robot owns time, the supervisor must see the others' tokens appear.
SERVICE_ORDER = ("robot", "camera", "localization", "planner", "actuator", "supervisor", "mission")
PR_SET_PDEATHSIG = 1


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


def _die_with_parent() -> None:
    # Linux: deliver SIGTERM to this child when the launcher dies, however it dies.
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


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
                list(argv), env=dict(env), preexec_fn=_die_with_parent, stdout=out, stderr=out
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


def start_stack(
    settings: Settings,
    group: ProcessGroup,
    *,
    router_listen: str | None,
    services: Sequence[str],
    service_args: Mapping[str, Sequence[str]] | None = None,
    extra_env: Mapping[str, str] | None = None,
    log_dir: str | None = None,
) -> None:
    """Start a router (unless ``router_listen`` is None) and ``services`` into ``group``.

    With ``log_dir`` each process logs to ``<log_dir>/<name>.log`` instead of the terminal.
    """
    env = {**os.environ, **settings.to_env(), **(extra_env or {})}

    def log_path(name: str) -> str | None:
        return os.path.join(log_dir, f"{name}.log") if log_dir else None

    if router_listen is not None:
        group.start(
            "router",
            service_argv("router", ["--listen", router_listen, "--log-level", settings.log_level]),
            env,
            log_path("router"),
        )
        host, port = endpoint_host_port(router_listen)
        wait_port(host, port, 15.0)
    for name in services:
        group.start(name, service_argv(name, (service_args or {}).get(name, ())), env, log_path(name))


def up(
    settings: Settings,
    *,
    router_listen: str | None,
    services: Sequence[str] | None = None,
    service_args: Mapping[str, Sequence[str]] | None = None,
    extra_env: Mapping[str, str] | None = None,
    ready: threading.Event | None = None,
) -> int:
    """Run the stack in the foreground until Ctrl-C, SIGTERM or a child's exit; then stop everything."""
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("signal %d: stopping everything", signum)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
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
        )
        log.info(
            "up: %s (%s clock, speed %g)",
            ", ".join(["router"] * (router_listen is not None) + names),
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
