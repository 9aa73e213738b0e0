"""Where a sample comes from (issue 14): replays, restarted publishers and other robots' keys, over real
Zenoh sessions through a router on 127.0.0.1 (a receiver, a sender and an "attacker" that captures and
re-puts samples)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest
import zenoh

from services.launcher import ProcessGroup, endpoint_host_port, service_argv, wait_port
from shared.bus import (
    ORIGIN,
    ORIGIN_VERSION,
    AliveSet,
    Bus,
    BusStats,
    Inbox,
    Origin,
    ReplayWindow,
    key_tag,
    open_session,
)
from shared.keys import Topic, key
from shared.messages import Command, MissionGoal, Pose
from shared.metrics import BusCollector
from shared.net import free_port
from shared.rawbus import raw_publisher, subscribe_raw
from shared.settings import BusSettings


def wait(cond: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def pose(t: float) -> Pose:
    return Pose(stamp_s=t, x_m=t, y_m=0.0, theta_rad=0.0)


@dataclass
class Net:
    """Three client sessions of one router; ``open`` adds more (a restarted process)."""

    receiver: zenoh.Session
    sender: zenoh.Session
    attacker: zenoh.Session
    open: Callable[[], zenoh.Session]


@pytest.fixture(scope="module")
def module_router() -> Iterator[str]:
    """One real router process on a free loopback port for the whole module (conftest's is per test)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    group = ProcessGroup()
    group.start(
        "router", service_argv("router", ["--listen", endpoint, "--log-level", "WARNING"]), os.environ
    )
    try:
        wait_port(*endpoint_host_port(endpoint), timeout_s=15.0)
        yield endpoint
    finally:
        group.stop()


@pytest.fixture
def net(module_router: str) -> Iterator[Net]:
    managers = []

    def open_one() -> zenoh.Session:
        cm = open_session(BusSettings(mode="client", connect=[module_router], connect_timeout_s=10.0))
        managers.append(cm)
        return cm.__enter__()

    try:
        yield Net(open_one(), open_one(), open_one(), open_one)
    finally:
        for cm in reversed(managers):
            cm.__exit__(None, None, None)


class Capture:
    """What an eavesdropper keeps of each sample: the key, the payload and the attachment, as bytes."""

    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self.samples: list[tuple[str, bytes, bytes | None]] = []
        self._sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        att = sample.attachment
        self.samples.append(
            (str(sample.key_expr), sample.payload.to_bytes(), att.to_bytes() if att is not None else None)
        )


def until_delivered(put: Callable[[float], None], box: Inbox, t0: float = 0.0) -> float:
    """Put fresh messages until one lands (a subscription takes a moment to reach the other peers); drain
    the rest; the stamp of the next fresh message."""
    t = t0
    for _ in range(200):
        put(t)
        t += 1.0
        if box.get(0.05) is not None:
            break
    else:
        pytest.fail("the subscriber never received a message")
    while box.get(0.2) is not None:
        pass
    return t


# -- the pure parts --------------------------------------------------------------------------------------


def test_replay_window_refuses_repeats_and_steps_back_and_stays_bounded() -> None:
    w = ReplayWindow(capacity=3)
    assert w.check(1, 0) and w.check(1, 1) and w.check(1, 5), "gaps are fine: streams drop"
    for seq in (5, 4, 0):
        assert not w.check(1, seq), f"seq {seq} after 5 must be a replay"
    assert w.check(2, 0), "another publisher starts at 0"
    for pid in (3, 4):
        assert w.check(pid, 7)
    assert len(w) == 3 and w.evicted == 1, "publisher 1 was the least recently heard"
    assert w.check(1, 0), "a forgotten publisher is new again (counted as evicted)"
    with pytest.raises(ValueError, match="at least one"):
        ReplayWindow(capacity=0)


def test_origin_attachment_is_21_bytes_bound_to_its_key_and_new_per_publisher() -> None:
    k = key("r1", Topic.POSE)
    a, b = Origin(k), Origin(k)
    assert a.publisher_id != b.publisher_id, "a restarted publisher is a new one"
    first, second = a.next(), a.next()
    assert len(first) == ORIGIN.size == 21
    assert ORIGIN.unpack(first) == (ORIGIN_VERSION, key_tag(k), a.publisher_id, 0)
    assert ORIGIN.unpack(second)[3] == 1 and a.seq == 2
    assert key_tag(k) != key_tag(key("r2", Topic.POSE))


def test_drop_and_reject_counters_are_exported() -> None:
    stats = BusStats()
    for table, topic in ((stats.replay, "pose"), (stats.wrong_key, "command"), (stats.unsourced, "pose")):
        BusStats._bump(table, topic)
    stats.reject("wheel_state", "future")
    window = ReplayWindow(capacity=1)
    stats.watch("pose", window)
    window.check(1, 0)
    window.check(2, 0)
    got = {
        (s.name, tuple(sorted(s.labels.items())), s.value)
        for m in BusCollector(lambda: stats, "actuator", "r1").collect()
        for s in m.samples
    }
    base = (("robot_id", "r1"), ("service", "actuator"))

    def sample(name: str, value: float, **labels: str) -> tuple[str, tuple[tuple[str, str], ...], float]:
        return name, tuple(sorted((*base, *labels.items()))), value

    for want in (
        sample("goalreach_bus_messages_dropped_total", 1, topic="pose", reason="replay"),
        sample("goalreach_bus_messages_dropped_total", 1, topic="pose", reason="unsourced"),
        sample("goalreach_bus_messages_dropped_total", 1, topic="command", reason="wrong_key"),
        sample("goalreach_bus_messages_rejected_total", 1, topic="wheel_state", reason="future"),
        sample("goalreach_bus_publishers_forgotten_total", 1, topic="pose"),
    ):
        assert want in got, f"{want} not among {sorted(got)}"
    assert stats.as_dict()["replay"] == {"pose": 1}


# -- over real sessions ----------------------------------------------------------------------------------


def test_replayed_samples_are_dropped_and_counted(net: Net) -> None:
    rx = Bus(net.receiver, "r1", "planner")
    tx = Bus(net.sender, "r1", "localization")
    got = Inbox()
    rx.subscribe(Topic.POSE, got.push)
    capture = Capture(net.attacker, key("r1", Topic.POSE))
    pub = tx.publisher(Topic.POSE)
    t = until_delivered(lambda s: pub.put(pose(s)), got)
    for k in range(3):
        pub.put(pose(t + k))
    assert wait(lambda: len(capture.samples) >= 4)
    received = [got.get(1.0) for _ in range(3)]
    assert [r.msg.stamp_s for r in received if r is not None] == [t, t + 1, t + 2]
    n0 = rx.stats.received["pose"]

    # The attacker re-puts captured samples from its own session: the newest, an older one (its publisher's
    # seq goes backwards), and one without the attachment.
    k_expr, newest, att = capture.samples[-1]
    _, older, att_older = capture.samples[-3]
    net.attacker.put(k_expr, newest, attachment=att)
    net.attacker.put(k_expr, older, attachment=att_older)
    net.attacker.put(k_expr, newest)
    assert wait(lambda: rx.stats.replay.get("pose") == 2 and rx.stats.unsourced.get("pose") == 1)
    assert got.get(0.3) is None, "no replay reaches the handler"
    assert rx.stats.received["pose"] == n0

    # The genuine publisher goes on undisturbed.
    pub.put(pose(t + 10))
    item = got.get(2.0)
    assert item is not None and item.msg.stamp_s == t + 10 and item.robot_id == "r1"
    tx.close()
    rx.close()


def test_a_restarted_publisher_starts_again_at_seq_zero(net: Net) -> None:
    rx = Bus(net.receiver, "r1", "supervisor")
    got = Inbox()
    rx.subscribe(Topic.MISSION_GOAL, got.push)
    first = Bus(net.sender, "r1", "mission")
    pub = first.publisher(Topic.MISSION_GOAL)

    def goal(t: float) -> MissionGoal:
        return MissionGoal(stamp_s=t, mission_id=f"m{t:g}", goals=[{"x": 1.0, "y": 2.0}])

    until_delivered(lambda s: pub.put(goal(s)), got)
    assert pub.origin.seq >= 1
    first.close()
    net.sender.close()

    # A new process: a new session, a new publisher id, its sequence from 0 again.
    restarted = Bus(net.open(), "r1", "mission")
    pub2 = restarted.publisher(Topic.MISSION_GOAL)
    assert pub2.origin.seq == 0
    for _ in range(200):
        pub2.put(goal(100.0))
        item = got.get(0.05)
        if item is not None:
            break
    else:
        pytest.fail("the restarted publisher's messages never arrived")
    assert item.msg.mission_id == "m100" and item.msg.seq == 0, "its first message, seq 0, is accepted"
    assert "mission_goal" not in rx.stats.replay
    restarted.close()
    rx.close()


def test_a_message_on_another_robots_key_never_reaches_a_robot_handler(net: Net) -> None:
    r1 = Bus(net.receiver, "r1", "actuator")
    fleet = Bus(net.receiver, "r1", "mission")
    mine, everyone = Inbox(), Inbox()
    r1.subscribe(Topic.COMMAND, mine.push)
    fleet.subscribe(Topic.COMMAND, everyone.push, robot_id="*")
    capture = Capture(net.attacker, "goalreach/r2/command")
    r1_sup = Bus(net.sender, "r1", "supervisor")
    r2_sup = Bus(net.sender, "r2", "supervisor")
    p1, p2 = r1_sup.publisher(Topic.COMMAND), r2_sup.publisher(Topic.COMMAND)

    def command(t: float, v: float) -> Command:
        return Command(stamp_s=t, v_mps=v, omega_radps=0.0, E_m=0.0, O_m=1.0)

    t = until_delivered(lambda s: p1.put(command(s, 0.1)), mine)
    while everyone.get(0.2) is not None:
        pass
    p2.put(command(t, 2.0))
    item = everyone.get(2.0)
    assert item is not None and item.robot_id == "r2", "a fleet-wide subscriber attributes by the key"
    assert wait(lambda: len(capture.samples) >= 1)

    # A put on a wildcard reaches every robot's subscriber in Zenoh: the key names no robot, so it is
    # dropped, even with an origin attachment for that key. And r2's captured sample re-put on r1's key
    # carries an origin published for r2's key.
    for wild in ("goalreach/*/command", "goalreach/**"):
        payload = command(t + 1, 2.0).model_dump_json().encode()
        net.attacker.put(wild, payload, attachment=Origin(wild).next())
    _, payload, att = capture.samples[0]
    net.attacker.put(key("r1", Topic.COMMAND), payload, attachment=att)
    assert wait(lambda: r1.stats.wrong_key.get("command") == 3 and fleet.stats.wrong_key.get("command") == 3)
    assert mine.get(0.3) is None, "nothing for another robot, or for every robot, reaches r1's handler"
    assert everyone.get(0.1) is None, "the wildcard puts name no robot, the re-put is r2's sample"

    # Liveliness: a token on a wildcard is no robot's service either.
    alive = AliveSet()
    r1.watch_alive(alive.update)
    token = net.attacker.liveliness().declare_token("goalreach/*/alive/supervisor")
    assert wait(lambda: r1.stats.wrong_key.get("alive", 0) >= 1)
    assert alive.services("r1") == set() and alive.robots() == set()
    token.undeclare()
    for b in (r1_sup, r2_sup, r1, fleet):
        b.close()


def test_raw_frames_carry_an_origin_and_replays_are_dropped(net: Net) -> None:
    rx = Bus(net.receiver, "r1", "mission")
    tx = Bus(net.sender, "r1", "camera")
    got = Inbox()
    subscribe_raw(rx, Topic.CAMERA_PREVIEW, lambda rid, b: got.push((rid, b)), decode=bytes, max_bytes=1000)
    capture = Capture(net.attacker, key("r1", Topic.CAMERA_PREVIEW))
    pub = raw_publisher(tx, Topic.CAMERA_PREVIEW)
    t = until_delivered(lambda s: pub.put(b"frame %g" % s, s), got)
    # The capture's own subscription may reach the router after the frames above (a race of the test,
    # seen in CI): keep putting fresh frames until it has one too.
    for _ in range(200):
        if capture.samples:
            break
        pub.put(b"frame %g" % t, t)
        t += 1.0
        time.sleep(0.02)
    assert wait(lambda: len(capture.samples) >= 1)
    while got.get(0.2) is not None:  # the extra frames, delivered as well
        pass
    k_expr, payload, att = capture.samples[-1]
    assert att is not None and len(att) == ORIGIN.size
    net.attacker.put(k_expr, payload, attachment=att)
    net.attacker.put(k_expr, payload)
    assert wait(lambda: rx.stats.replay.get("camera_preview") == 1)
    assert wait(lambda: rx.stats.unsourced.get("camera_preview") == 1)
    assert got.get(0.3) is None
    pub.put(b"fresh", 0.0)
    item = got.get(2.0)
    assert item == ("r1", b"fresh")
    tx.close()
    rx.close()
