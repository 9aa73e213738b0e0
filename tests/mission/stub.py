"""A bus stand-in for tests that run the mission service's bridge and app in-process, without Zenoh.

``StubBus`` gives the bridge publishers that record what was put (and can run a check at each put), so the
real :class:`~services.mission.bridge.Bridge`, :class:`~services.mission.db.Database` and FastAPI app can be
driven directly: by hypothesis, by the durability child process, and by the commit-order test.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.mission.app import create_app
from services.mission.bridge import Bridge
from services.mission.db import Database
from services.mission.settings import MissionSettings
from shared.keys import Topic
from tests.mission.conftest import TOKEN


@dataclass
class StubPublisher:
    topic: Topic
    sent: list[Any]
    on_put: Callable[[Topic, Any], None] | None = None

    def put(self, msg: Any) -> None:
        if self.on_put is not None:
            self.on_put(self.topic, msg)
        self.sent.append((self.topic, msg))


@dataclass
class StubBus:
    """Just what :class:`Bridge` needs from :class:`shared.bus.Bus` when it is not started."""

    robot_id: str = "r1"
    sent: list[Any] = field(default_factory=list)
    on_put: Callable[[Topic, Any], None] | None = None

    def publisher(self, topic: Topic, **_: object) -> StubPublisher:
        return StubPublisher(topic, self.sent, self._put)

    def _put(self, topic: Topic, msg: Any) -> None:
        if self.on_put is not None:
            self.on_put(topic, msg)


def stub_bridge(
    db_path: Path | str = ":memory:", max_events: int = 100_000, **settings: Any
) -> tuple[Bridge, StubBus]:
    """A bridge over a stub bus, with the supervisor, localization and robot marked alive."""
    s = MissionSettings(api_token=TOKEN, db_path=Path(str(db_path)), db_max_events=max_events, **settings)
    bus = StubBus()
    bridge = Bridge(bus, Database(db_path, max_events), s)  # type: ignore[arg-type]
    for service in ("supervisor", "localization", "robot"):
        bridge.alive.update("r1", service, True)
    return bridge, bus


def stub_app(**settings: Any) -> tuple[Any, Bridge, StubBus]:
    bridge, bus = stub_bridge(**settings)
    return create_app(bridge.settings, bridge), bridge, bus
