"""Hold and history (issue 16) through the real mission service, router, localization and supervisor.

The robot, planner and actuator are the fake of conftest.py (robot time 10x wall time); a small publisher
here adds the actuator's telemetry, so the history has measured speeds and wheels too.
"""

from __future__ import annotations

import csv
import io
import math
import threading
import time
from collections.abc import Iterator

import pytest
from mcap.reader import make_reader

from shared.keys import Topic
from shared.messages import Telemetry
from tests.mission.conftest import FakeRobot, wait_until

pytestmark = pytest.mark.integration
ENDED = ("completed", "cancelled", "rejected", "failed")


@pytest.fixture(scope="module")
def stack(api_stack) -> Iterator[tuple[object, FakeRobot]]:
    svc, fake = api_stack
    pub = fake.actuator_bus.publisher(Topic.TELEMETRY)
    stop = threading.Event()

    def telemetry() -> None:
        while not stop.wait(0.1 / fake.speed):  # 10 Hz of robot time: light on a loaded machine
            v, w = fake.command
            pub.put(
                Telemetry(
                    stamp_s=fake.t_s,
                    v_ref_mps=v,
                    omega_ref_radps=w,
                    v_meas_mps=v,
                    omega_meas_radps=w,
                    wheel_speed_mps=[v - 0.3 * w, v + 0.3 * w, v - 0.3 * w, v + 0.3 * w],
                    u=[0.1] * 4,
                    chi_hat=[0.0] * 4,
                )
            )

    thread = threading.Thread(target=telemetry, daemon=True)
    thread.start()
    yield svc, fake
    stop.set()
    thread.join(timeout=5.0)


def history(svc, mid: str, **params) -> dict:
    r = svc.get(f"/api/v1/missions/{mid}/history", params=params)
    assert r.status_code == 200, r.text
    return r.json()


def reasons(svc, mid: str) -> list[str]:
    return [t["reason"] for t in svc.get(f"/api/v1/missions/{mid}/transitions").json()["data"]]


def test_hold_pauses_a_mission_until_acknowledged_and_its_history_is_kept(stack) -> None:
    svc, fake = stack
    goal = {"x": round(fake.x, 2), "y": round(fake.y + 6.0, 2)}
    r = svc.post(
        "/api/v1/missions", {"goals": [goal], "safe_site": {"x": round(fake.x, 2), "y": round(fake.y, 2)}}
    )
    assert r.status_code == 201, r.text
    mid = r.json()["id"]
    wait_until(lambda: svc.mission(mid)["state"] == "running", 10.0, "running")
    wait_until(lambda: fake.command[0] > 0.2, 10.0, "the robot driving")
    first = wait_until(lambda: history(svc, mid)["samples_stored"] >= 5, 10.0, "samples while running")
    grown = wait_until(lambda: history(svc, mid)["samples_stored"] > 10, 10.0, "more samples while running")
    assert first and grown

    r = svc.post("/api/v1/supervisor/hold", {"code": "obstacle", "detail": "a pallet on the track"})
    assert r.status_code == 202, r.text
    held = r.json()
    assert (held["mode"], held["reason"], held["latched"]) == ("BRAKE", "operator_hold", True), held
    wait_until(lambda: svc.mission(mid)["state"] == "awaiting_ack", 10.0, "the mission awaiting an ack")
    log = svc.get(f"/api/v1/missions/{mid}/transitions").json()["data"]
    hold = [t for t in log if t["reason"] == "operator_hold"]
    assert hold and "obstacle" in hold[0]["detail"] and "a pallet on the track" in hold[0]["detail"]
    wait_until(lambda: fake.command == (0.0, 0.0), 10.0, "the robot at rest")
    rest = (fake.x, fake.y)
    time.sleep(1.5)  # 15 robot s: a fault's latched brake would have gone to SAFE_RETURN long ago
    sup = svc.get("/api/v1/supervisor").json()
    assert (sup["mode"], sup["reason"], sup["latched"]) == ("BRAKE", "operator_hold", True), sup
    assert math.hypot(fake.x - rest[0], fake.y - rest[1]) < 1e-6, "a held robot does not move"
    assert "braked_to_rest" not in reasons(svc, mid) and "holding" not in reasons(svc, mid)
    assert svc.mission(mid)["goals"][0]["state"] == "active", "the hold pauses the goal, it does not abort it"
    cancel = svc.post(f"/api/v1/missions/{mid}/cancel")
    assert cancel.status_code == 409 and cancel.json()["detail"] == "cancel_rejected", cancel.text
    assert svc.post("/api/v1/missions", {"goals": [goal]}).status_code == 409

    ack = svc.post("/api/v1/supervisor/acknowledge")
    assert ack.status_code in (200, 202), ack.text
    assert ack.json()["mission_id"] == mid
    wait_until(lambda: svc.mission(mid)["state"] in ENDED, 60.0, "the mission resumed and ended")
    m = svc.mission(mid)
    assert m["state"] == "completed" and m["goals"][0]["state"] == "reached", m
    assert reasons(svc, mid).count("acknowledged") == 1

    h = history(svc, mid, max_samples=100_000)
    samples = h["samples"]
    modes = [s["mode"] for s in samples]
    assert "BRAKE" in modes and modes[-1] in ("RUN", "WARNING"), "the history shows the hold and the resume"
    assert all(b["t"] > a["t"] for a, b in zip(samples, samples[1:], strict=False)), "robot time order"
    steps = [round(b["t"] - a["t"], 3) for a, b in zip(samples, samples[1:], strict=False)]
    assert sorted(steps)[len(steps) // 2] == pytest.approx(0.1), f"10 Hz of robot time: {steps[:20]}"
    assert any(s["wheel_speed_mps"] is not None and s["v_meas"] is not None for s in samples)
    assert {t["reason"] for t in h["transitions"]} >= {"mission_loaded", "operator_hold", "acknowledged"}
    assert [g["state"] for g in h["goals"]] == ["reached"]
    stored = h["samples_stored"]
    time.sleep(0.5)
    assert history(svc, mid)["samples_stored"] == stored, "nothing is sampled after the end, all is kept"
    assert len(history(svc, mid, max_samples=10)["samples"]) == min(10, stored)

    r = svc.get(f"/api/v1/missions/{mid}/export.csv")
    assert r.status_code == 200 and "attachment" in r.headers["content-disposition"]
    assert len(list(csv.DictReader(io.StringIO(r.text)))) == stored
    r = svc.get(f"/api/v1/robots/r1/missions/{mid}/export.mcap")
    assert r.status_code == 200
    summary = make_reader(io.BytesIO(r.content)).get_summary()
    assert summary is not None and summary.statistics is not None
    counts = {
        ch.topic: summary.statistics.channel_message_counts.get(i, 0) for i, ch in summary.channels.items()
    }
    assert counts["/pose"] == sum(s["x"] is not None for s in samples) > 0
    assert counts["/transitions"] == len(h["transitions"])


def test_hold_without_a_mission_under_the_fleet_path_and_its_acknowledge(stack) -> None:
    svc, _fake = stack
    wait_until(
        lambda: all(m["state"] in ENDED for m in svc.get("/api/v1/missions").json()["data"]),
        30.0,
        "no mission",
    )
    r = svc.post("/api/v1/robots/r1/supervisor/hold", {"code": "maintenance", "detail": "tyre change"})
    assert r.status_code == 202, r.text
    assert (r.json()["mode"], r.json()["latched"], r.json()["reason"]) == ("BRAKE", True, "operator_hold")
    refused = svc.post("/api/v1/missions", {"goals": [{"x": 1.0, "y": 1.0}]})
    assert refused.status_code == 409 and refused.json()["detail"] == "supervisor_latched", refused.text
    ack = svc.post("/api/v1/robots/r1/supervisor/acknowledge")
    assert ack.status_code == 200, ack.text
    assert ack.json()["outcome"] == "accepted" and ack.json()["mission"] is None
    sup = wait_until(
        lambda: (s := svc.get("/api/v1/supervisor").json())["mode"] == "RUN" and not s["latched"] and s,
        10.0,
        "released to idle",
    )
    assert sup
    log = svc.get("/api/v1/supervisor/transitions", params={"limit": 5}).json()["data"]
    # The last mission, complete, stays loaded in the supervisor: the release goes back to it.
    newest = [t["reason"] for t in log[:3]]
    assert newest in (
        ["acknowledged", "operator_hold", "mission_complete"],
        ["mission_complete", "acknowledged", "operator_hold"],
    ), newest
    assert "tyre change" in next(t["detail"] for t in log if t["reason"] == "operator_hold")


def test_a_fault_after_the_mission_completed_can_be_acknowledged_through_the_api(stack) -> None:
    """A completed mission stays watched (the paper's fault on arrival at the last goal sends the robot home);
    its latch must be acknowledgeable through the API although no mission is in progress there (before:
    409 no_active_mission, a new mission 409 supervisor_latched, cancel 409: a dead end)."""
    svc, fake = stack
    wait_until(
        lambda: all(m["state"] in ENDED for m in svc.get("/api/v1/missions").json()["data"]),
        30.0,
        "no mission",
    )
    r = svc.post("/api/v1/missions", {"goals": [{"x": fake.x, "y": fake.y + 0.8}], "on_failure": "hold"})
    assert r.status_code == 201, r.text
    mid = r.json()["id"]
    wait_until(lambda: svc.mission(mid)["state"] == "completed", 60.0, "completed")
    f = svc.post("/api/v1/faults", {"kind": "pose_jump", "magnitude": 0.5, "duration_s": 0.25})
    assert f.status_code in (200, 201, 202), f.text
    wait_until(lambda: svc.get("/api/v1/supervisor").json()["latched"], 20.0, "latched by the fault")
    wait_until(lambda: fake.command == (0.0, 0.0), 20.0, "at rest")

    def acknowledged() -> bool:
        ack = svc.post("/api/v1/supervisor/acknowledge")
        assert ack.status_code in (200, 202, 409), ack.text
        return ack.status_code != 409 or not svc.get("/api/v1/supervisor").json()["latched"]

    # The fault lasts 0.25 robot s: an acknowledge inside it is followed by the pose jumping back, a second
    # pose_jump that latches again (seen in CI: acknowledged at 54.75 s, latched again at 54.90 s). That is
    # the supervisor doing its job; the operator acknowledges again, and then a new mission is accepted.
    accepted: list[str] = []

    def released_and_accepting() -> bool:
        wait_until(acknowledged, 30.0, "the acknowledge accepted (409 only while the robot still brakes)")
        if svc.get("/api/v1/supervisor").json()["latched"]:
            return False
        again = svc.post("/api/v1/missions", {"goals": [{"x": fake.x, "y": fake.y + 0.5}]})
        assert again.status_code in (201, 409), again.text
        if again.status_code == 201:
            accepted.append(again.json()["id"])
        return bool(accepted)

    wait_until(released_and_accepting, 40.0, "released, and a new mission accepted")
    svc.post(f"/api/v1/missions/{accepted[0]}/cancel")
