"""Process plumbing shared by every service: logging set-up and stop-on-signal."""

from __future__ import annotations

import logging
import signal
import sys
import threading
from collections.abc import Callable
from typing import Protocol

import zenoh

from shared.bus import Bus, Recorder, open_session
from shared.settings import Settings


def setup_logging(level: str = "INFO", service: str = "goalreach") -> None:
    """Log to stderr with the service name, so interleaved logs of `goalreach up` stay readable."""
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format=f"%(asctime)s {service} %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
        force=True,
    )


def stop_event_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM, so a service loop can finish and close its session cleanly."""
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        logging.getLogger(__name__).info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


class Runnable(Protocol):
    def run(self, stop: threading.Event) -> object: ...


def serve(service: str, settings: Settings, build: Callable[[Bus], Runnable]) -> int:
    """Open the session, build the node, run it until SIGINT/SIGTERM, then release everything."""
    setup_logging(settings.log_level, service)
    stop = stop_event_on_signals()
    log = logging.getLogger(service)
    try:
        with open_session(settings.bus) as session:
            bus = Bus(session, settings.robot_id, service, Recorder.from_settings(settings.record, service))
            try:
                node = build(bus)
                log.info("%s up for robot %s (%s clock)", service, settings.robot_id, settings.clock.mode)
                node.run(stop)
            finally:
                bus.close()
    except zenoh.ZError as exc:
        log.error("cannot join the Zenoh network at %s: %s", ", ".join(settings.bus.connect), exc)
        return 2
    log.info("%s stopped", service)
    return 0
