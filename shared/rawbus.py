"""Binary publish/subscribe next to the typed JSON :class:`shared.bus.Bus`: for payloads that are not a
JSON model, such as the stereo frames of :mod:`shared.frames`.

The same rules as the typed bus hold: keys from :mod:`shared.keys`, streams drop under congestion rather
than block the sender, express (no batching delay), entities registered with the bus so that
:meth:`Bus.close` undeclares them, and a payload that is too large or fails to decode is logged
(rate-limited, through the bus's drop log), counted in the bus's :class:`~shared.bus.BusStats` and
dropped before it reaches a service's core. Every sample carries the publisher's
:class:`~shared.bus.Origin` attachment, and a subscriber runs the typed bus's :class:`~shared.bus.Intake`
on it: the size cap, the key, the origin and the replay window are checked on the received sample before a
byte of the payload is copied or parsed.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Generic, TypeVar

import zenoh

from shared.bus import Bus, BusStats, Intake, Origin, Resubscriber, Watched
from shared.keys import Topic, key

T = TypeVar("T")


class RawPublisher:
    """Publishes raw payloads on one topic; notes put times for the flight recorder's timing."""

    def __init__(
        self,
        bus: Bus,
        topic: Topic,
        *,
        robot_id: str | None = None,
        priority: zenoh.Priority = zenoh.Priority.DATA,
    ) -> None:
        self.topic = topic
        key_expr = key(robot_id or bus.robot_id, topic)
        self.origin = Origin(key_expr)
        self._publisher = bus.declare_publisher(
            key_expr,
            congestion_control=zenoh.CongestionControl.DROP,
            express=True,
            priority=priority,
        )
        bus._entities.append(self._publisher)
        rec = bus.recorder
        self._timing = rec if rec is not None and rec.timing else None
        self._lock = threading.Lock()

    def put(self, payload: bytes, stamp_s: float) -> None:
        """Send ``payload``; ``stamp_s`` (robot time of its content) only labels the timing record."""
        with self._lock:
            if self._timing is not None:
                self._timing.mark("put", self.topic, stamp_s, time.perf_counter())
            self._publisher.put(payload, attachment=self.origin.next())


def raw_publisher(
    bus: Bus, topic: Topic, *, robot_id: str | None = None, priority: zenoh.Priority = zenoh.Priority.DATA
) -> RawPublisher:
    """Declare a raw publisher for ``topic`` of this bus's robot (or ``robot_id``); a lower ``priority``
    travels in its own Zenoh queue, so it can never hold up (or congest away) the data streams."""
    return RawPublisher(bus, topic, robot_id=robot_id, priority=priority)


class _RawCallback(Generic[T]):
    def __init__(
        self,
        bus: Bus,
        intake: Intake,
        on_message: Callable[[str, T], None],
        decode: Callable[[bytes], T],
        stamp_of: Callable[[T], float] | None,
    ) -> None:
        self.bus, self.intake, self.on_message, self.decode = bus, intake, on_message, decode
        self.topic, self.stamp_of = intake.topic, stamp_of
        rec = bus.recorder
        self.timing = rec if rec is not None and rec.timing else None
        self.watched: Watched | None = None

    def __call__(self, sample: zenoh.Sample) -> None:
        entered = time.perf_counter() if self.timing is not None else 0.0
        if self.watched is not None:
            Resubscriber.heard(self.watched)
        sender = self.intake.admit(sample)
        if sender is None:
            return
        stats, name = self.bus.stats, self.topic.value
        try:
            msg = self.decode(sample.payload.to_bytes())
        except ValueError as exc:  # FrameError and every decoder's own errors derive from it
            BusStats._bump(stats.malformed, name)
            self.bus._drops.warn(self.topic.value, f"{sample.key_expr}: {exc}")
            return
        BusStats._bump(stats.received, name)
        if self.timing is not None and self.stamp_of is not None:
            self.timing.mark("rcv", self.topic, self.stamp_of(msg), entered)
        self.on_message(sender, msg)


def subscribe_raw(
    bus: Bus,
    topic: Topic,
    on_message: Callable[[str, T], None],
    *,
    decode: Callable[[bytes], T],
    max_bytes: int,
    robot_id: str | None = None,
    stamp_of: Callable[[T], float] | None = None,
) -> None:
    """Subscribe to raw payloads of ``topic``; ``on_message(robot_id, decode(payload))`` for each good one.

    A payload over ``max_bytes``, on another key, without its origin or replayed is dropped before it is
    copied (:class:`~shared.bus.Intake`); one whose ``decode`` raises ValueError is dropped.
    ``robot_id="*"`` subscribes to every robot, each payload attributed to the robot its key names.
    ``stamp_of`` labels receipts in the timing record. The subscription is declared again when it falls
    silent (:class:`~shared.bus.Resubscriber`; raw topics are streams).
    """
    intake = Intake(bus.stats, bus._drops, topic, robot_id or bus.robot_id, max_bytes)
    callback = _RawCallback(bus, intake, on_message, decode, stamp_of)
    callback.watched = bus.resubscriber.declare(topic, intake.key_expr, callback)
