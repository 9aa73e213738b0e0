"""Dead routes over lossy links (issue 14), over a real router on 127.0.0.1 and Zenoh over UDP through the
user-space relay: a subscriber and a publisher declared while every datagram is lost still carry the stream
once the loss ends (silent stream subscriptions are declared again, respelled; publishers on a lossy session
declare nothing); over TCP a silent stream is declared again with its own key."""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import pytest
import zenoh

from services.experiments.relay import Relay
from services.launcher import ProcessGroup, endpoint_host_port, service_argv, wait_port
from shared.bus import REDECLARE_AFTER_S, Bus, open_session, redeclare_key
from shared.keys import Topic, key
from shared.messages import Clock
from shared.net import free_port
from shared.settings import BusSettings


def wait(cond: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def test_each_respelling_matches_the_key_and_differs_from_the_last() -> None:
    k = key("r1", Topic.CLOCK)
    spelled = [redeclare_key(k, n) for n in range(1, len("goalreach") + 2)]
    assert len(set(spelled)) == len(spelled), spelled
    assert all(s != k and "$*" in s.split("/")[0] for s in spelled), "the wildcard is in the first chunk"
    for s in spelled:
        assert zenoh.KeyExpr(s).includes(zenoh.KeyExpr(k)), s
        assert s.split("/", 1)[1] == "r1/clock", "only the first chunk changes"
    assert redeclare_key(k, len("goalreach") + 2) == spelled[0], "the spellings cycle (bounded)"
    assert redeclare_key(k, 0) == k
    # Patterns too: nothing before the first wildcard chunk, so Zenoh declares no prefix mapping for it.
    assert redeclare_key("*/r1/**", 3) == "*/r1/**"
    for pattern, member in (("goalreach/r1/heartbeat/*", "goalreach/r1/heartbeat/planner"),
                            ("goalreach/*/pose", "goalreach/r7/pose")):  # fmt: skip
        for n in range(1, 4):
            spelled_pattern = redeclare_key(pattern, n)
            assert "$*" in spelled_pattern.split("/")[0], spelled_pattern
            assert zenoh.KeyExpr(spelled_pattern).includes(zenoh.KeyExpr(member))


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def tcp_udp_router() -> Iterator[tuple[str, int]]:
    """A real router listening on TCP and UDP; yields (TCP endpoint, UDP port)."""
    tcp, udp = f"tcp/127.0.0.1:{free_port()}", _free_udp_port()
    group = ProcessGroup()
    argv = ["--listen", tcp, "--listen", f"udp/127.0.0.1:{udp}", "--log-level", "WARNING"]
    group.start("router", service_argv("router", argv), os.environ)
    try:
        wait_port(*endpoint_host_port(tcp), timeout_s=15.0)
        yield tcp, udp
    finally:
        group.stop()


@contextmanager
def through_relay(tcp: str, relay: Relay) -> Iterator[tuple[Relay, zenoh.Session, zenoh.Session]]:
    """``relay`` started, a session straight to the router's ``tcp`` endpoint and one through the relay
    (over UDP when the relay is a UDP one)."""
    scheme = "udp" if relay.udp else "tcp"
    with (
        relay,
        open_session(BusSettings(connect=[tcp], connect_timeout_s=10.0)) as direct,
        open_session(
            BusSettings(connect=[f"{scheme}/127.0.0.1:{relay.listen_port}"], connect_timeout_s=10.0)
        ) as relayed,
    ):
        yield relay, direct, relayed


class Clocks:
    """Puts a clock message every 20 ms on a thread until stopped."""

    def __init__(self, bus: Bus) -> None:
        self.pub = bus.publisher(Topic.CLOCK)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        k = 0
        while not self.stop.is_set():
            k += 1
            self.pub.put(Clock(stamp_s=0.05 * k, seq=k, epoch=1))
            time.sleep(0.02)

    def __enter__(self) -> Clocks:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(timeout=2.0)


@pytest.mark.integration
def test_a_subscriber_declared_during_total_loss_hears_the_stream_once_declared_again(
    tcp_udp_router: tuple[str, int],
) -> None:
    tcp, udp = tcp_udp_router
    heard: list[float] = []
    with through_relay(tcp, Relay(target=("127.0.0.1", udp), udp=True, seed=0)) as (relay, producer, lossy):
        consumer = Bus(lossy, "r1", "supervisor")
        with Clocks(Bus(producer, "r1", "robot")):
            time.sleep(0.5)
            relay.set_loss(1.0)  # the declaration (and its key mapping) is lost on the way
            consumer.subscribe(Topic.CLOCK, lambda item: heard.append(time.monotonic()))
            time.sleep(0.5)
            relay.set_loss(0.0)
            healed = time.monotonic()
            assert wait(lambda: len(heard) >= 20, REDECLARE_AFTER_S + 6.0), (
                f"{len(heard)} clocks heard, redeclared {consumer.stats.redeclared}"
            )
        assert consumer.stats.redeclared.get("clock", 0) >= 1
        assert heard[0] - healed >= 0.5 * REDECLARE_AFTER_S, "heard only after the declaration was repeated"
        ((topic, spelled, attempts),) = consumer.resubscriber.followed()
        assert topic == "clock" and attempts >= 1 and "$*" in spelled, "a lossy session respells the key"
        assert consumer.stats.received.get("clock", 0) == len(heard)
        assert relay.stats()["up"]["lost"] > 0
        consumer.close()


@pytest.mark.integration
def test_over_tcp_a_silent_stream_is_declared_again_with_its_own_key_and_heard_when_it_resumes(
    tcp_udp_router: tuple[str, int],
) -> None:
    tcp, _ = tcp_udp_router
    heard: list[float] = []
    with (
        open_session(BusSettings(connect=[tcp], connect_timeout_s=10.0)) as producer,
        open_session(BusSettings(connect=[tcp], connect_timeout_s=10.0)) as plain,
    ):
        consumer = Bus(plain, "r1", "supervisor")
        consumer.subscribe(Topic.CLOCK, lambda item: heard.append(time.monotonic()))
        # No producer for longer than the silence bound: the subscription is declared again, same key (the
        # access control of a secure deployment allows that spelling only).
        assert wait(lambda: consumer.stats.redeclared.get("clock", 0) >= 1, REDECLARE_AFTER_S + 3.0)
        ((topic, spelled, attempts),) = consumer.resubscriber.followed()
        assert (topic, spelled) == ("clock", key("r1", Topic.CLOCK)) and attempts >= 1
        with Clocks(Bus(producer, "r1", "robot")):
            assert wait(lambda: len(heard) >= 20, 5.0), f"{len(heard)} clocks heard after the producer came"
            count = consumer.stats.redeclared["clock"]
            time.sleep(REDECLARE_AFTER_S + 0.5)
            assert consumer.stats.redeclared["clock"] == count, "a stream that is heard is left alone"
        consumer.close()
        assert consumer.resubscriber.followed() == []


@pytest.mark.integration
def test_a_publisher_declared_during_total_loss_is_heard_once_the_loss_ends(
    tcp_udp_router: tuple[str, int],
) -> None:
    tcp, udp = tcp_udp_router
    heard: list[float] = []
    with through_relay(tcp, Relay(target=("127.0.0.1", udp), udp=True, seed=0)) as (relay, plain, lossy):
        consumer = Bus(plain, "r1", "supervisor")
        consumer.subscribe(Topic.CLOCK, lambda item: heard.append(time.monotonic()))
        producer = Bus(lossy, "r1", "robot")
        assert producer.lossy and not consumer.lossy
        time.sleep(0.5)
        relay.set_loss(1.0)  # a declared publisher's key mapping would be lost here
        with Clocks(producer):
            time.sleep(0.5)
            relay.set_loss(0.0)
            healed = time.monotonic()
            assert wait(lambda: len(heard) >= 20, 5.0), f"{len(heard)} clocks heard after the loss ended"
        assert heard[0] - healed < 1.0, "the first put after the loss arrives: nothing had to be declared"
        assert consumer.stats.redeclared == {}, "the consumer heard its stream: nothing declared again"
        producer.close()
        consumer.close()


@pytest.mark.integration
def test_after_a_tcp_partition_longer_than_the_silence_bound_the_stream_is_heard_again(
    tcp_udp_router: tuple[str, int],
) -> None:
    """The subscription is declared again while its link is down (the stream went silent); once the link
    heals and the session reconnects, the stream must come back (a respelled key here was refused by the
    access control of the four-host run and left the bus deaf: the exact key is kept over TCP)."""
    tcp, _ = tcp_udp_router
    port = int(tcp.rsplit(":", 1)[1])
    heard: list[float] = []
    with through_relay(tcp, Relay(target=("127.0.0.1", port))) as (relay, producer, cut):
        consumer = Bus(cut, "r1", "supervisor")
        consumer.subscribe(Topic.CLOCK, lambda item: heard.append(time.monotonic()))
        with Clocks(Bus(producer, "r1", "robot")):
            assert wait(lambda: len(heard) >= 10, 5.0), "the stream flows before the partition"
            relay.partition()
            assert wait(lambda: consumer.stats.redeclared.get("clock", 0) >= 1, REDECLARE_AFTER_S + 3.0)
            relay.heal()
            healed = time.monotonic()
            assert wait(lambda: bool(heard) and heard[-1] > healed, 10.0), "heard again after the heal"
            assert wait(lambda: sum(1 for t in heard if t > healed) >= 20, 5.0)
        ((topic, spelled, _),) = consumer.resubscriber.followed()
        assert spelled == key("r1", Topic.CLOCK), "over TCP the exact key is kept"
        consumer.close()
