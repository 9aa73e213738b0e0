"""Liveliness and event subscriptions over a link that loses declarations (shared/lossy.py), over a real
router on 127.0.0.1 and Zenoh over UDP through the user-space relay: a token declared while every datagram
is lost is covered by the service's heartbeats, a service that goes away is still seen to leave, and an
event subscription declared during the loss hears its events once it is declared again."""

from __future__ import annotations

import json
import threading
import time

import pytest

import shared.lossy
from services.experiments.relay import Relay
from shared.bus import (
    LOSSY_OPEN_TIMEOUT_MS,
    OPEN_TIMEOUT_KEY,
    REDECLARE_AFTER_S,
    ZENOH_DEFAULTS_MS,
    AliveSet,
    Bus,
    open_session,
    zenoh_config,
)
from shared.keys import Topic
from shared.lossy import HEARTBEAT_TIMEOUT_S, AliveMerge
from shared.messages import GoalEvent, GoalStatus, Point
from shared.settings import BusSettings
from tests.shared.test_resubscribe import Clocks, tcp_udp_router, through_relay, wait

__all__ = ["tcp_udp_router"]  # the fixture, used by name below


def test_a_service_is_alive_while_its_token_or_a_fresh_heartbeat_says_so() -> None:
    changes: list[tuple[str, str, bool]] = []
    lock = threading.Lock()

    def record(rid: str, service: str, alive: bool) -> None:
        with lock:
            changes.append((rid, service, alive))

    merge = AliveMerge(record, timeout_s=60.0)  # its own thread expires nothing during the test
    try:
        merge.beat("r1", "planner")
        merge.beat("r1", "planner")
        merge.token("r1", "planner", True)
        assert changes == [("r1", "planner", True)], "one change for beats and a token that agree"
        merge.token("r1", "planner", False)
        assert changes == [("r1", "planner", True)], "the token went, the beats are fresh: still alive"
        merge.expire(time.monotonic() + 61.0)
        assert changes[-1] == ("r1", "planner", False), "no token and no fresh beat: gone"
        merge.token("r1", "actuator", True)
        merge.token("r1", "actuator", False)
        assert changes[-2:] == [("r1", "actuator", True), ("r1", "actuator", False)], (
            "tokens alone, as before"
        )
        merge.expire(time.monotonic() + 61.0)
        assert len(changes) == 4, "nothing left to expire"
    finally:
        merge.undeclare()


@pytest.mark.integration
def test_a_token_declared_during_total_loss_is_covered_by_heartbeats_and_its_end_is_seen(
    tcp_udp_router: tuple[str, int],
) -> None:
    tcp, udp = tcp_udp_router
    with through_relay(tcp, Relay(target=("127.0.0.1", udp), udp=True, seed=0)) as (relay, direct, lossy):
        watcher = Bus(direct, "r1", "actuator")  # over TCP: it never sends a heartbeat
        seen = AliveSet()
        watcher.watch_alive(seen.update)
        supervisor = Bus(lossy, "r1", "supervisor")
        assert supervisor.lossy and not watcher.lossy
        time.sleep(0.5)
        # Everything the supervisor declares is lost: its own watch of the robot's services (two wildcard
        # patterns), a stream subscription and its token. With the patterns spelled as they are, Zenoh
        # would also have declared their prefixes (goalreach/r1/...), lost too, and refused every later
        # put and declaration under them (the heartbeats included): measured in the 5 % impair row.
        relay.set_loss(1.0)
        supervisor.watch_alive(AliveSet().update)
        clocks: list[float] = []
        supervisor.subscribe(Topic.CLOCK, lambda item: clocks.append(time.monotonic()))
        supervisor.declare_alive()
        time.sleep(0.5)
        assert not seen.is_alive("r1", "supervisor")
        relay.set_loss(0.0)
        assert seen.wait_for("r1", {"supervisor"}, 3.0), "the heartbeats did not cover the lost token"
        with Clocks(Bus(direct, "r1", "robot")):
            assert wait(lambda: len(clocks) >= 10, REDECLARE_AFTER_S + 4.0), "the stream stayed deaf"
        supervisor.close()  # the service goes away: its beats stop (its token never reached the router)
        gone = time.monotonic()
        assert wait(lambda: not seen.is_alive("r1", "supervisor"), HEARTBEAT_TIMEOUT_S + 2.0)
        assert time.monotonic() - gone <= HEARTBEAT_TIMEOUT_S + 1.0
        watcher.close()


def event(stamp_s: float) -> GoalEvent:
    at = Point(x=1.0, y=0.0)
    return GoalEvent(stamp_s=stamp_s, goal_index=0, goal=at, final=at, error_m=0.0, status=GoalStatus.REACHED)


@pytest.mark.integration
def test_an_event_subscription_declared_during_total_loss_hears_events_once_declared_again(
    tcp_udp_router: tuple[str, int], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(shared.lossy, "EVENT_REFRESH_S", 1.0)
    tcp, udp = tcp_udp_router
    heard: list[GoalEvent] = []
    with through_relay(tcp, Relay(target=("127.0.0.1", udp), udp=True, seed=0)) as (relay, direct, lossy):
        producer = Bus(direct, "r1", "planner")
        pub = producer.publisher(Topic.GOAL_EVENT)
        consumer = Bus(lossy, "r1", "supervisor")
        time.sleep(0.5)
        relay.set_loss(1.0)  # the event subscription's declaration is lost
        consumer.subscribe(Topic.GOAL_EVENT, lambda item: heard.append(item.msg))
        time.sleep(0.5)
        relay.set_loss(0.0)
        healed = time.monotonic()
        k = 0

        def reached() -> bool:
            nonlocal k
            k += 1
            pub.put(event(0.1 * k))
            time.sleep(0.1)
            return bool(heard)

        assert wait(reached, 5.0), f"no event heard; declared {consumer.events.declared()}"  # type: ignore[union-attr]
        assert time.monotonic() - healed >= 0.4, "heard only after the subscription was declared again"
        ((spelled, attempts),) = consumer.events.declared()  # type: ignore[union-attr]
        assert attempts >= 1 and "$*" in spelled
        n = len(heard)
        time.sleep(2.5)  # declared again twice more, new spelling first: nothing heard twice
        pub.put(event(100.0))
        assert wait(lambda: len(heard) == n + 1, 2.0), len(heard)
        assert [e.stamp_s for e in heard] == sorted({e.stamp_s for e in heard}), (
            "an event was delivered twice"
        )
        consumer.close()
        producer.close()


@pytest.mark.integration
def test_a_lossy_session_joins_when_its_first_handshake_is_lost(tcp_udp_router: tuple[str, int]) -> None:
    """Every datagram lost for the first 1.5 s of the open: the next attempt, a second later, gets through
    (Zenoh's own open timeout of 10 s would outlast the 5 s allowed here)."""
    _, udp = tcp_udp_router
    relay = Relay(target=("127.0.0.1", udp), udp=True, seed=0)
    with relay:
        relay.set_loss(1.0)
        threading.Timer(1.5, relay.set_loss, args=(0.0,)).start()
        began = time.monotonic()
        settings = BusSettings(connect=[f"udp/127.0.0.1:{relay.listen_port}"], connect_timeout_s=5.0)
        assert json.loads(zenoh_config(settings).get_json(OPEN_TIMEOUT_KEY)) == LOSSY_OPEN_TIMEOUT_MS
        with open_session(settings) as session:
            assert not session.is_closed()
        assert time.monotonic() - began >= 1.5
        assert relay.stats()["up"]["lost"] > 0
    tcp = BusSettings(connect=["tcp/127.0.0.1:7447"])
    assert json.loads(zenoh_config(tcp).get_json(OPEN_TIMEOUT_KEY)) == ZENOH_DEFAULTS_MS[OPEN_TIMEOUT_KEY]
