"""A service's own counters in Prometheus text format: what its bus received, dropped and spent in handlers.

Every service run by :func:`shared.runtime.serve` (and the mission service, on its ``/metrics``) exports

| metric | type | labels | meaning |
|---|---|---|---|
| goalreach_bus_messages_received_total | counter | topic | decoded and handed to the service |
| goalreach_bus_messages_dropped_total | counter | topic, reason | dropped unseen (reasons below) |
| goalreach_bus_messages_rejected_total | counter | topic, reason | decoded, then refused by the service |
| goalreach_bus_publishers_forgotten_total | counter | topic | publishers evicted from replay windows |
| goalreach_bus_subscriptions_redeclared_total | counter | topic | silent streams subscribed again |
| goalreach_bus_callback_seconds_total | counter | topic | wall time in handlers, lock wait included |
| goalreach_bus_callback_max_seconds | gauge | topic | the longest single handler call |
| goalreach_service_info | gauge | clock | 1 while the service runs |
| process_* | | | CPU seconds, resident memory, open files (prometheus_client) |

Drop reasons, in the order the bus checks them (:data:`shared.bus.DROP_REASONS`): ``oversize`` (over the
topic's cap), ``wrong_key`` (not the subscribed robot's key, a wildcard, or an origin published for another
key), ``unsourced`` (no origin attachment), ``replay`` (a publisher's seq not newer than its last),
``malformed`` (failed validation). Rejection reasons: ``backwards`` and ``future`` (a stamp against the
robot clock, :mod:`shared.stamps`), ``unanswered`` (a wheel command that answers no recent wheel state).

Every metric carries the labels ``service`` and ``robot_id``, so the files of all services can be merged.
Where they go is chosen by the environment when the service starts (not at import):

| variable | meaning | default |
|---|---|---|
| GOALREACH_METRICS_DIR | rewrite ``<dir>/<service>.prom`` every interval and at stop | off |
| GOALREACH_METRICS_INTERVAL_S | seconds between rewrites of the file | 5 |
| GOALREACH_METRICS_PORT | serve ``http://HOST:PORT/metrics`` | off |
| GOALREACH_METRICS_HOST | address the port binds | 127.0.0.1 |

The file is in the format of node_exporter's textfile collector and suits ``goalreach up``, where every
service shares one environment; the port suits one service per environment (``goalreach service NAME``):
under ``goalreach up`` only the first service would get it.

Counters are read from :class:`shared.bus.BusStats` when scraped; nothing is counted twice.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from wsgiref.simple_server import WSGIServer

from prometheus_client import CollectorRegistry, write_to_textfile
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from shared.bus import BusStats
from shared.settings import SettingsError

log = logging.getLogger(__name__)
ENV_PREFIX = "GOALREACH_METRICS_"


class BusCollector(Collector):
    """Reads buses' :class:`~shared.bus.BusStats` at every scrape: one service's, or one per robot of a
    process that serves several robots (:mod:`services.robot.fleet`), each family once with every robot's
    samples (a family repeated in one exposition is an error to Prometheus' parser)."""

    def __init__(self, stats: Callable[[], BusStats], service: str, robot_id: str) -> None:
        self._sources: list[tuple[Callable[[], BusStats], list[str]]] = [(stats, [service, robot_id])]

    def add(self, stats: Callable[[], BusStats], service: str, robot_id: str) -> None:
        """Export one more bus (another robot of the same process)."""
        self._sources.append((stats, [service, robot_id]))

    def collect(self) -> Iterator[Metric]:
        names = ["service", "robot_id", "topic"]
        received = CounterMetricFamily(
            "goalreach_bus_messages_received", "messages decoded and handed to the service", labels=names
        )
        dropped = CounterMetricFamily(
            "goalreach_bus_messages_dropped",
            "messages dropped before the service saw them (oversize: over the topic's cap; wrong_key: not "
            "this robot's key; unsourced: no origin; replay: a publisher's seq not newer than its last; "
            "malformed: failed validation)",
            labels=[*names, "reason"],
        )
        rejected = CounterMetricFamily(
            "goalreach_bus_messages_rejected",
            "messages the service decoded and then refused (a stamp against the robot clock, a wheel "
            "command answering no recent state)",
            labels=[*names, "reason"],
        )
        forgotten = CounterMetricFamily(
            "goalreach_bus_publishers_forgotten",
            "publishers the replay windows evicted, least recently heard first",
            labels=names,
        )
        redeclared = CounterMetricFamily(
            "goalreach_bus_subscriptions_redeclared",
            "stream subscriptions declared again after a silence (shared.bus.Resubscriber)",
            labels=names,
        )
        spent = CounterMetricFamily(
            "goalreach_bus_callback_seconds", "wall seconds in the service's handlers", labels=names
        )
        longest = GaugeMetricFamily(
            "goalreach_bus_callback_max_seconds", "the longest single handler call", labels=names
        )
        for source, labels in self._sources:
            stats = source()
            for topic, n in sorted(dict(stats.received).items()):
                received.add_metric([*labels, topic], n)
            for reason, table in stats.drops().items():
                for topic, n in sorted(table.items()):
                    dropped.add_metric([*labels, topic, reason], n)
            for reason, rtable in sorted(dict(stats.rejected).items()):
                for topic, n in sorted(dict(rtable).items()):
                    rejected.add_metric([*labels, topic, reason], n)
            for topic, n in sorted(stats.forgotten().items()):
                forgotten.add_metric([*labels, topic], n)
            for topic, n in sorted(dict(stats.redeclared).items()):
                redeclared.add_metric([*labels, topic], n)
            for topic, sec in sorted(dict(stats.callback_s).items()):
                spent.add_metric([*labels, topic], sec)
            for topic, sec in sorted(dict(stats.callback_max_s).items()):
                longest.add_metric([*labels, topic], sec)
        yield from (received, dropped, rejected, forgotten, redeclared, spent, longest)


class InfoCollector(Collector):
    """``goalreach_service_info{service, robot_id, clock} 1``: which service a scrape or file is from (one
    sample per robot the process serves)."""

    def __init__(self, service: str, robot_id: str, clock: str) -> None:
        self._values = [[service, robot_id, clock]]

    def add(self, service: str, robot_id: str, clock: str) -> None:
        self._values.append([service, robot_id, clock])

    def collect(self) -> Iterator[Metric]:
        info = GaugeMetricFamily(
            "goalreach_service_info", "1 while the service runs", labels=["service", "robot_id", "clock"]
        )
        for values in self._values:
            info.add_metric(values, 1.0)
        yield info


def service_registry(
    stats: Callable[[], BusStats],
    service: str,
    robot_id: str,
    clock: str,
    more: Sequence[tuple[Callable[[], BusStats], str]] = (),
) -> CollectorRegistry:
    """One service's registry (not prometheus_client's global one: a test process starts many).

    ``more``: the buses of further robots the same process serves, ``(stats, robot_id)`` each (one
    process simulating several robots, :mod:`services.robot.fleet`).
    """
    from prometheus_client import PlatformCollector, ProcessCollector

    registry = CollectorRegistry()
    buses = BusCollector(stats, service, robot_id)
    info = InfoCollector(service, robot_id, clock)
    for more_stats, more_id in more:
        buses.add(more_stats, service, more_id)
        info.add(service, more_id, clock)
    registry.register(buses)
    registry.register(info)
    ProcessCollector(registry=registry)
    PlatformCollector(registry=registry)
    return registry


@dataclass(frozen=True)
class MetricsSettings:
    """Where a service's metrics go (module docstring); everything off by default."""

    directory: Path | None = None
    interval_s: float = 5.0
    port: int | None = None
    host: str = "127.0.0.1"

    @classmethod
    def from_env(cls, env: Mapping[str, str]) -> MetricsSettings:
        def get(name: str) -> str | None:
            value = env.get(ENV_PREFIX + name)
            return value if value not in (None, "") else None

        directory = get("DIR")
        interval, port = get("INTERVAL_S"), get("PORT")
        try:
            interval_s = float(interval) if interval is not None else cls.interval_s
            port_n = int(port) if port is not None else None
        except ValueError as exc:
            raise SettingsError(f"GOALREACH_METRICS_INTERVAL_S or GOALREACH_METRICS_PORT: {exc}") from exc
        if not interval_s > 0:
            raise SettingsError(f"GOALREACH_METRICS_INTERVAL_S must be positive, not {interval_s}")
        if port_n is not None and not 0 <= port_n <= 65535:
            raise SettingsError(f"GOALREACH_METRICS_PORT must be a TCP port (0-65535), not {port_n}")
        return cls(
            directory=Path(directory) if directory is not None else None,
            interval_s=interval_s,
            port=port_n,
            host=get("HOST") or cls.host,
        )

    @property
    def enabled(self) -> bool:
        return self.directory is not None or self.port is not None


class MetricsExporter:
    """Writes a registry to ``<dir>/<service>.prom`` and/or serves it on a port while the context is open.

    A failure to export (a read-only directory, a port in use) is logged and the service runs on: metrics
    are for the operator, and losing them must never stop a robot.
    """

    def __init__(self, registry: CollectorRegistry, service: str, settings: MetricsSettings) -> None:
        self.registry = registry
        self.settings = settings
        self.path = settings.directory / f"{service}.prom" if settings.directory is not None else None
        self.address: tuple[str, int] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._server: WSGIServer | None = None

    def __enter__(self) -> MetricsExporter:
        if self.path is not None:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self.write()
            except OSError as exc:
                log.warning("metrics: cannot write %s (%s); the file export is off", self.path, exc)
                self.path = None
            else:
                self._thread = threading.Thread(target=self._loop, name="metrics-file", daemon=True)
                self._thread.start()
        if self.settings.port is not None:
            from prometheus_client import start_http_server

            try:
                server, _ = start_http_server(self.settings.port, self.settings.host, self.registry)
            except OSError as exc:
                log.warning(
                    "metrics: cannot serve on %s:%d (%s); the port export is off",
                    self.settings.host,
                    self.settings.port,
                    exc,
                )
            else:
                self._server = server
                self.address = (self.settings.host, int(server.server_address[1]))
                log.info("metrics at http://%s:%d/metrics", *self.address)
        return self

    def write(self) -> None:
        if self.path is not None:
            # prometheus_client writes a temporary file and renames it: a reader never sees half a file.
            write_to_textfile(str(self.path), self.registry)

    def _loop(self) -> None:
        while not self._stop.wait(self.settings.interval_s):
            try:
                self.write()
            except OSError as exc:
                log.warning("metrics: cannot write %s: %s", self.path, exc)

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        try:
            self.write()  # the final counts, so a short run leaves its numbers behind
        except OSError as err:
            log.warning("metrics: cannot write %s: %s", self.path, err)
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
