"""The bridge inbox's batches: stream messages wait for the worker's next batch, an event, a supervisor state
or a backlog wakes it at once, and a batch keeps the arrival order (services/mission/inbox.py)."""

from __future__ import annotations

import threading
import time

from services.mission.inbox import WAKE_TOPICS, BoundedInbox
from shared.bus import Received
from shared.keys import Topic
from shared.messages import (
    Command,
    FaultEvent,
    FaultKind,
    GoalEvent,
    Message,
    Mode,
    Point,
    Pose,
    Reference,
    SupervisorState,
    Telemetry,
    Transition,
)

STREAMS: dict[Topic, Message] = {
    Topic.POSE: Pose(stamp_s=1.0, x_m=0.0, y_m=0.0, theta_rad=0.0),
    Topic.REFERENCE: Reference(stamp_s=1.0, v_mps=0.2, omega_radps=0.0),
    Topic.COMMAND: Command(stamp_s=1.0, v_mps=0.2, omega_radps=0.0, E_m=1.0, O_m=2.5),
    Topic.TELEMETRY: Telemetry(
        stamp_s=1.0,
        v_ref_mps=0.2,
        omega_ref_radps=0.0,
        v_meas_mps=0.2,
        omega_meas_radps=0.0,
        wheel_speed_mps=[0.2] * 4,
        u=[0.1] * 4,
        chi_hat=[0.0] * 4,
    ),
}
WAKERS: dict[Topic, Message] = {
    Topic.SUPERVISOR: SupervisorState(stamp_s=1.0, mode=Mode.RUN, reason="rho_ok", rho=0.4, E_m=1.0, O_m=2.5),
    Topic.TRANSITION: Transition(stamp_s=1.0, from_mode=Mode.RUN, to_mode=Mode.BRAKE, reason="pose_jump"),
    Topic.GOAL_EVENT: GoalEvent(
        stamp_s=1.0,
        mission_id="m",
        goal_index=0,
        goal=Point(x=1.0, y=0.0),
        final=Point(x=1.0, y=0.0),
        error_m=0.0,
    ),
    Topic.FAULT_EVENT: FaultEvent(
        stamp_s=1.0, fault_id="f-1", kind=FaultKind.POSE_JUMP, service="robot", action="applied"
    ),
}
WAIT_S = 1.0  # long against a wake-up, short against a test run


def drain_in_thread(inbox: BoundedInbox, timeout_s: float) -> tuple[threading.Thread, dict[str, object]]:
    got: dict[str, object] = {}

    def run() -> None:
        t0 = time.monotonic()
        got["items"] = inbox.drain(timeout_s)
        got["waited_s"] = time.monotonic() - t0

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    time.sleep(0.05)  # the drain is waiting
    return thread, got


def test_waking_topics_are_the_events_and_the_supervisor_state() -> None:
    assert set(WAKERS) == WAKE_TOPICS, "every topic that wakes the worker is tested below"
    assert not set(STREAMS) & WAKE_TOPICS


def test_a_stream_message_waits_for_the_drain_timeout_not_longer() -> None:
    for topic, msg in STREAMS.items():
        inbox = BoundedInbox(64)
        thread, got = drain_in_thread(inbox, 0.3)
        item = Received(topic, "r1", msg)
        inbox.push(item)
        thread.join(timeout=5.0)
        assert got["items"] == [item], f"{topic.value}: handed over with the batch"
        waited = got["waited_s"]
        assert isinstance(waited, float) and 0.25 <= waited < 0.3 + WAIT_S, (
            f"{topic.value} woke the worker after {waited:.3f} s: streams wait for the batch"
        )


def test_an_event_or_a_supervisor_state_wakes_the_worker_with_everything_in_arrival_order() -> None:
    for topic, msg in WAKERS.items():
        inbox = BoundedInbox(64)
        thread, got = drain_in_thread(inbox, 30.0)
        before = [Received(t, "r1", m) for t, m in STREAMS.items()]
        for item in before:
            inbox.push(item)
        waker = Received(topic, "r1", msg)
        inbox.push(waker)
        thread.join(timeout=5.0)
        assert not thread.is_alive(), f"{topic.value} did not wake the worker"
        waited = got["waited_s"]
        assert isinstance(waited, float) and waited < WAIT_S, f"{topic.value}: woke after {waited:.3f} s"
        assert got["items"] == [*before, waker], f"{topic.value}: the batch keeps the arrival order"


def test_a_waking_message_already_waiting_is_drained_without_waiting() -> None:
    # Pushed while the worker was busy with the last batch: nobody was waiting to be notified.
    inbox = BoundedInbox(64)
    pose = Received(Topic.POSE, "r1", STREAMS[Topic.POSE])
    state = Received(Topic.SUPERVISOR, "r1", WAKERS[Topic.SUPERVISOR])
    inbox.push(state)
    inbox.push(pose)
    t0 = time.monotonic()
    assert inbox.drain(30.0) == [state, pose]
    assert time.monotonic() - t0 < WAIT_S
    assert inbox.drain(0.0) == [] and len(inbox) == 0


def test_a_backlog_of_half_the_stream_limit_wakes_the_worker_before_anything_is_refused() -> None:
    inbox = BoundedInbox(16)  # the smallest inbox the settings allow: four stream messages
    assert inbox.wake_at == 2 and inbox.max_streams == 4
    thread, got = drain_in_thread(inbox, 30.0)
    backlog = [Received(t, "r1", m) for t, m in list(STREAMS.items())[: inbox.wake_at]]
    for item in backlog:
        inbox.push(item)
    thread.join(timeout=5.0)
    assert not thread.is_alive(), "the backlog did not wake the worker"
    assert got["items"] == backlog
    assert inbox.counters() == {"depth": 0, "high_water": 2}, "nothing refused"
