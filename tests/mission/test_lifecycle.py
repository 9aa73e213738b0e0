"""A mission from submission to the end, through a fault, a safe return and an acknowledge; and a restart.

The real router, localization, supervisor and mission service run as processes; the fake robot of
conftest.py plays the robot, planner and actuator with robot time 10x the wall clock.
"""

from __future__ import annotations

import math
import signal
import time

import pytest
from websockets.sync.client import connect

from services.mission.settings import MissionSettings
from shared.settings import SettingsError
from tests.mission.conftest import AUTH, start_mission_service, start_router, wait_until

pytestmark = pytest.mark.integration
GOALS = [{"x": 0.0, "y": 1.5}, {"x": 1.2, "y": 2.4}, {"x": 0.0, "y": 3.0}]
ENDED = ("completed", "cancelled", "rejected", "failed")


def test_mission_lifecycle_fault_safe_return_acknowledge_complete(fake_stack, group, tmp_path) -> None:
    endpoint, _fake = fake_stack
    svc = start_mission_service(group, endpoint, tmp_path / "mission.sqlite3")
    wait_until(lambda: svc.get("/api/v1/ready").status_code == 200, 20.0, "readiness")
    fault = {
        "kind": "pose_jump",
        "magnitude": 0.5,
        "duration_s": 0.25,
        "trigger": {"type": "at_goal", "at_goal_index": 0},
    }
    r = svc.post("/api/v1/missions", {"goals": GOALS, "safe_site": {"x": 0.0, "y": 0.0}, "faults": [fault]})
    assert r.status_code == 201, r.text
    mid = r.json()["id"]
    fid = r.json()["fault_ids"][0]
    # Goal 0 is reached, the fault fires on arrival there, goal 1 is aborted and the robot returns.
    m = wait_until(
        lambda: (m := svc.mission(mid))["state"] == "awaiting_ack" and m, 60.0, "safe site reached"
    )
    goals = m["goals"]
    assert [g["state"] for g in goals] == ["reached", "aborted", "pending"], goals
    assert goals[0]["error_m"] <= 0.10 and goals[0]["final"] is not None
    assert goals[0]["started_s"] is not None and goals[0]["ended_s"] > goals[0]["started_s"]
    assert m["safe_site"]["state"] == "reached" and m["safe_site"]["error_m"] <= 0.10
    sup = svc.get("/api/v1/supervisor").json()
    assert (sup["mode"], sup["reason"], sup["latched"]) == ("SAFE_RETURN", "safe_site_reached", True)
    f = svc.get(f"/api/v1/faults/{fid}").json()
    assert f["detected"] and f["supervisor_reaction"][0]["reason"] == "pose_jump", f
    assert [t["to_mode"] for t in f["supervisor_reaction"][:2]] == ["BRAKE", "SAFE_RETURN"]
    assert 0.0 <= f["detection_latency_s"] <= 0.2, "the supervisor brakes at the first jumped pose"
    reasons = [t["reason"] for t in svc.get(f"/api/v1/missions/{mid}/transitions").json()["data"]]
    assert reasons[0] == "mission_loaded" and "braked_to_rest" in reasons and "safe_site_reached" in reasons

    ack = svc.post("/api/v1/supervisor/acknowledge")
    assert ack.status_code == 200 and ack.json()["outcome"] == "accepted", ack.text
    m = wait_until(lambda: (m := svc.mission(mid))["state"] == "completed" and m, 60.0, "mission complete")
    assert [g["state"] for g in m["goals"]] == ["reached", "aborted", "reached"]
    errors = [m["goals"][0]["error_m"], m["goals"][2]["error_m"], m["safe_site"]["error_m"]]
    assert m["rmse_m"] == pytest.approx(math.sqrt(sum(e * e for e in errors) / 3))
    assert m["goals_reached"] == 2 and m["ended_s"] is not None
    again = svc.post("/api/v1/supervisor/acknowledge")
    assert again.status_code == 409 and again.json()["detail"] == "no_active_mission"


def test_restart_loses_nothing_and_keeps_following_the_mission(fake_stack, group, tmp_path) -> None:
    endpoint, _fake = fake_stack
    db = tmp_path / "mission.sqlite3"
    svc = start_mission_service(group, endpoint, db)
    wait_until(lambda: svc.get("/api/v1/ready").status_code == 200, 20.0, "readiness")
    mid = svc.post("/api/v1/missions", {"goals": GOALS}).json()["id"]
    wait_until(lambda: svc.mission(mid)["goals"][0]["state"] == "reached", 60.0, "goal 0 reached")
    before = svc.mission(mid)
    transitions_before = svc.get("/api/v1/supervisor/transitions").json()["count"]
    svc.proc.send_signal(signal.SIGKILL)  # no clean shutdown: the database must still be whole
    svc.proc.wait(10)
    svc.client.close()

    svc2 = start_mission_service(group, endpoint, db, port=svc.port)
    after = svc2.mission(mid)
    assert after["goals"][0] == before["goals"][0], "a recorded result survives the restart"
    assert after["created_at"] == before["created_at"]
    assert svc2.get("/api/v1/supervisor/transitions").json()["count"] >= transitions_before
    m = wait_until(lambda: (m := svc2.mission(mid))["state"] in ENDED and m, 60.0, "the same mission ends")
    assert m["state"] == "completed", m
    # Goals that ended while the service was down are unknown; the ones it saw have results.
    assert m["goals"][0]["state"] == "reached" and m["goals"][2]["state"] == "reached", m["goals"]
    settled = wait_until(
        lambda: svc2.mission(mid)["goals"][1]["state"] in ("reached", "unknown"), 5.0, "goal 1 settled"
    )
    assert settled
    assert svc2.get("/api/v1/missions").json()["count"] == 1


def test_requests_needing_a_missing_service_get_503_and_store_nothing(group, tmp_path) -> None:
    endpoint = start_router(group)
    svc = start_mission_service(group, endpoint, tmp_path / "mission.sqlite3")
    r = svc.post("/api/v1/missions", {"goals": GOALS})
    assert r.status_code == 503 and r.json()["detail"] == "supervisor_unavailable", r.text
    r = svc.post("/api/v1/faults", {"kind": "pose_jump"})
    assert r.status_code == 503 and r.json()["detail"] == "fault_target_unavailable", r.text
    assert svc.get("/api/v1/missions").json()["count"] == 0 and svc.get("/api/v1/faults").json()["count"] == 0
    ready = svc.get("/api/v1/ready")
    assert ready.status_code == 503 and not ready.json()["checks"]["supervisor_alive"]
    assert svc.get("/api/v1/supervisor").json()["detail"] == "supervisor_state_unknown"


def test_sigterm_stops_the_service_promptly_with_a_dashboard_connected(group, tmp_path) -> None:
    endpoint = start_router(group)
    svc = start_mission_service(group, endpoint, tmp_path / "mission.sqlite3")
    url = f"ws://127.0.0.1:{svc.port}/api/v1/telemetry/ws"
    with connect(url, open_timeout=10, additional_headers=AUTH) as ws:
        ws.recv(timeout=5.0)
        t0 = time.monotonic()
        svc.proc.send_signal(signal.SIGTERM)
        code = svc.proc.wait(10)
    assert code == 0, f"exit code {code}"
    assert time.monotonic() - t0 < 6.0, "a connected WebSocket must not delay the stop"


def test_settings_come_from_the_environment() -> None:
    s = MissionSettings.from_env(
        {"GOALREACH_HTTP_PORT": "9001", "GOALREACH_API_TOKEN": "a-long-token", "GOALREACH_ROBOT_ID": "r7"}
    )
    assert (s.http_port, s.api_token.get_secret_value(), s.common.robot_id) == (9001, "a-long-token", "r7")
    assert not s.token_generated and s.http_host == "127.0.0.1"
    generated = MissionSettings.from_env({})
    assert generated.token_generated and len(generated.api_token.get_secret_value()) >= 16
    assert generated.http_port == 8080
    for env, words in (
        ({"GOALREACH_HTTP_PORT": "http"}, "http_port"),
        ({"GOALREACH_API_TOKEN": "short"}, "api_token"),
        ({"GOALREACH_TELEMETRY_HZ": "2"}, "telemetry_hz"),
    ):
        with pytest.raises(SettingsError, match=words):
            MissionSettings.from_env(env)
