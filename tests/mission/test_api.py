"""The mission service's HTTP API, run as a real process over a real router with the real supervisor.

The robot, planner and actuator are the small fake of conftest.py; the localization and the supervisor are
the real services.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from websockets.sync.client import connect

from tests.mission.conftest import AUTH, TOKEN, wait_until

pytestmark = pytest.mark.integration
WEB = Path(__file__).resolve().parents[2] / "web"
FAR = [{"x": 0.0, "y": 40.0}]  # far enough that a test mission is still running when the test is done


def cancel_live(svc) -> None:
    """Cancel whatever mission is in progress and wait until it has ended."""
    live = [
        m
        for m in svc.get("/api/v1/missions").json()["data"]
        if m["state"] not in ("completed", "cancelled", "rejected", "failed")
    ]
    for m in live:
        svc.post(f"/api/v1/missions/{m['id']}/cancel")
        wait_until(lambda m=m: svc.mission(m["id"])["state"] == "cancelled", 30.0, f"{m['id']} cancelled")


def test_health_readiness_and_openapi_are_served(api_stack) -> None:
    svc, _ = api_stack
    assert svc.get("/api/v1/health").json()["status"] == "ok"
    ready = svc.get("/api/v1/ready").json()
    assert ready["ready"] and all(ready["checks"].values()), ready
    schema = svc.get("/openapi.json").json()
    paths = set(schema["paths"])
    for path in (
        "/api/v1/missions",
        "/api/v1/missions/{mission_id}",
        "/api/v1/supervisor",
        "/api/v1/supervisor/acknowledge",
        "/api/v1/faults",
        "/api/v1/robots",
        "/api/v1/health",
    ):
        assert path in paths, f"{path} missing from the OpenAPI schema"
    assert "HTTPBearer" in json.dumps(schema["components"]["securitySchemes"])
    assert svc.get("/docs").status_code == 200


def test_dashboard_is_served_and_makes_no_external_requests(api_stack) -> None:
    svc, _ = api_stack
    page = svc.get("/")
    assert page.status_code == 200 and 'id="mode-badge"' in page.text
    vendored = ("vendor/leaflet-1.9.4/leaflet.js", "vendor/uplot-1.6.32/uPlot.iife.min.js")
    for name in ("app.js", "style.css", *vendored):
        assert svc.get(f"/{name}").status_code == 200, name
    # The vendored libraries name their project in a licence comment; what the page loads is checked in the
    # browser (test_dashboard_operator.py).
    for path in sorted(WEB.rglob("*")):
        if not path.is_file() or WEB / "vendor" in path.parents:
            continue
        text = path.read_text()
        # The SVG namespace is an identifier, not a request.
        urls = [u for u in re.findall(r"(?:https?:)?//[\w.-]+\.\w+", text) if "www.w3.org" not in u]
        assert not urls, f"{path.name} refers to external resources: {urls}"


MUTATING = [
    ("/api/v1/missions", {"goals": FAR}),
    ("/api/v1/missions/m-none/cancel", None),
    ("/api/v1/supervisor/acknowledge", None),
    ("/api/v1/faults", {"kind": "pose_noise", "magnitude": 0.001, "duration_s": 0.1}),
]


@pytest.mark.parametrize(("path", "body"), MUTATING, ids=[p for p, _ in MUTATING])
def test_mutating_endpoints_need_the_bearer_token(api_stack, path: str, body) -> None:
    svc, _ = api_stack
    missing = svc.client.post(path, json=body)
    assert missing.status_code == 401 and missing.json()["detail"] == "missing_token", missing.text
    assert missing.headers["www-authenticate"] == "Bearer"
    wrong = svc.client.post(path, json=body, headers={"Authorization": "Bearer not-the-token"})
    assert wrong.status_code == 403 and wrong.json()["detail"] == "invalid_token", wrong.text
    scheme = svc.client.post(path, json=body, headers={"Authorization": f"Basic {TOKEN}"})
    assert scheme.status_code == 401, "only a bearer token counts"
    assert svc.get("/api/v1/missions").status_code == 200, "reading needs no token"


BAD_MISSIONS = [
    ({"goals": []}, "goals", "at least 1"),
    ({"goals": [{"x": 1.0}]}, "goals.0.y", "required"),
    ({"goals": [{"x": "far", "y": 1.0}]}, "goals.0.x", "valid number"),
    ({"goals": [{"x": 1.0, "y": 1.0}], "colour": "red"}, "colour", "not permitted"),
    ({"goals": [{"x": 1.0, "y": 2e5}]}, "goals.0.y", "less than or equal"),
    ({"goals": FAR, "goal_tol_m": 0}, "goal_tol_m", "greater than 0"),
    ({"goals": FAR, "on_failure": "explode"}, "on_failure", "safe_return"),
    ({"goals": FAR, "planner": "magic"}, "planner", "paper"),
    ({"goals": FAR, "faults": [{"kind": "wheel_stuck"}]}, "faults.0", "needs a wheel index"),
    ({"goals": FAR, "faults": [{"kind": "pose_dropout", "magnitude": 1}]}, "faults.0", "takes no magnitude"),
    (
        {"goals": FAR, "faults": [{"kind": "pose_jump", "trigger": {"type": "at_goal", "at_goal_index": 1}}]},
        "faults.0.trigger.at_goal_index",
        "out of range",
    ),
    (
        {"goals": FAR, "faults": [{"kind": "pose_jump", "trigger": {"type": "someday"}}]},
        "faults.0.trigger",
        "does not match any of the expected tags",
    ),
]


def test_bad_missions_get_422_saying_what_is_wrong_and_nothing_is_stored(api_stack) -> None:
    svc, _ = api_stack
    cancel_live(svc)
    before = svc.get("/api/v1/missions").json()["count"]
    for body, where, words in BAD_MISSIONS:
        r = svc.post("/api/v1/missions", body)
        assert r.status_code == 422, f"{body}: {r.status_code} {r.text}"
        message = r.json()["message"]
        assert where in message and words in message, (
            f"{body}: message {message!r} should name {where}: {words}"
        )
    assert svc.get("/api/v1/missions").json()["count"] == before, "a refused mission must not be stored"
    r = svc.client.post(
        "/api/v1/missions", content=b"{not json", headers={**AUTH, "content-type": "application/json"}
    )
    assert r.status_code == 422 and "JSON" in r.json()["message"]


BAD_FAULTS = [
    ({"kind": "wheel_power_loss"}, "needs a wheel index"),
    ({"kind": "pose_jump", "wheel": 1}, "takes no wheel index"),
    ({"kind": "wheel_stuck", "wheel": 4}, "less than or equal to 3"),
    ({"kind": "pose_melt"}, "kind"),
    ({"kind": "clear", "duration_s": 1.0}, "clear takes no duration_s"),
    ({"kind": "pose_jump", "trigger": {"type": "after", "after_s": -1}}, "greater than 0"),
    ({"kind": "pose_jump", "trigger": {"type": "at_goal"}}, "at_goal_index"),
    ({"kind": "pose_jump", "magnitude": float("inf")}, "magnitude"),
]


def test_bad_faults_get_422_and_are_not_injected(api_stack) -> None:
    svc, _ = api_stack
    before = svc.get("/api/v1/faults").json()["count"]
    for body, words in BAD_FAULTS:
        content = json.dumps(body).replace("Infinity", "1e999").encode()
        r = svc.client.post(
            "/api/v1/faults", content=content, headers={**AUTH, "content-type": "application/json"}
        )
        assert r.status_code == 422, f"{body}: {r.status_code} {r.text}"
        assert words in r.json()["message"], f"{body}: {r.json()['message']!r} should say {words!r}"
    cancel_live(svc)
    r = svc.post("/api/v1/faults", {"kind": "pose_jump", "trigger": {"type": "at_goal", "at_goal_index": 0}})
    assert r.status_code == 409 and r.json()["detail"] == "no_active_mission", r.text
    assert svc.get("/api/v1/faults").json()["count"] == before


def test_one_mission_at_a_time_then_cancel(api_stack) -> None:
    svc, _ = api_stack
    cancel_live(svc)
    body = {"goals": FAR, "safe_site": {"x": 0.0, "y": 0.0}, "name": "far", "planner": "paper"}
    r = svc.post("/api/v1/missions", body)
    assert r.status_code == 201, r.text
    m = r.json()
    assert m["planner"] == "paper"
    assert r.headers["location"] == f"/api/v1/missions/{m['id']}"
    assert m["state"] in ("pending", "running") and m["goals"][0]["state"] in ("pending", "active")
    running = wait_until(lambda: svc.mission(m["id"])["state"] == "running", 10.0, "running")
    assert running
    wait_until(lambda: svc.mission(m["id"])["goals"][0]["state"] == "active", 10.0, "goal 0 active")
    second = svc.post("/api/v1/missions", {"goals": FAR})
    assert second.status_code == 409 and second.json()["detail"] == "mission_in_progress", second.text
    assert m["id"] in second.json()["message"]
    sup = svc.get("/api/v1/supervisor").json()
    assert sup["mission_id"] == m["id"] and sup["mode"] in ("RUN", "WARNING")
    # The mission's planner reached the supervisor's goal for the planner, over the bus.
    assert sup["active_goal"]["planner"] == "paper" and sup["active_goal"]["attempt"] == 0
    assert sup["safety_circle"] is not None and sup["safety_circle"]["r"] == pytest.approx(sup["O"])
    r = svc.post(f"/api/v1/missions/{m['id']}/cancel")
    assert r.status_code in (200, 202), r.text
    wait_until(lambda: svc.mission(m["id"])["state"] == "cancelled", 30.0, "cancelled after braking to rest")
    again = svc.post(f"/api/v1/missions/{m['id']}/cancel")
    assert again.status_code == 409 and again.json()["detail"] == "mission_not_active"
    assert svc.get("/api/v1/missions/m-nope").json()["detail"] == "mission_not_found"
    assert svc.post("/api/v1/missions/m-nope/cancel").status_code == 404
    log = svc.get(f"/api/v1/missions/{m['id']}/transitions").json()["data"]
    assert [t["reason"] for t in log][:1] == ["mission_loaded"] and "cancelled" in [t["reason"] for t in log]
    ack = svc.post("/api/v1/supervisor/acknowledge")
    assert ack.status_code == 409 and ack.json()["detail"] == "no_active_mission"


def test_faults_are_listed_with_their_events_and_robot_time_triggers(api_stack) -> None:
    svc, fake = api_stack
    cancel_live(svc)
    r = svc.post("/api/v1/faults", {"kind": "pose_noise", "magnitude": 0.001, "duration_s": 0.2})
    assert r.status_code == 201, r.text
    fid = r.json()["id"]
    done = wait_until(
        lambda: (f := svc.get(f"/api/v1/faults/{fid}").json())["state"] == "cleared" and f,
        15.0,
        "fault cleared",
    )
    assert [e["action"] for e in done["events"]] == ["armed", "applied", "cleared"]
    assert {e["service"] for e in done["events"]} == {"localization"}
    assert done["cleared_s"] - done["applied_s"] == pytest.approx(0.2, abs=0.051)
    later = svc.post(
        "/api/v1/faults", {"kind": "wheel_stuck", "wheel": 2, "trigger": {"type": "after", "after_s": 500}}
    )
    assert later.status_code == 201, later.text
    f = later.json()
    assert (f["kind"], f["wheel"], f["state"]) == ("wheel_stuck", 2, "sent"), (
        "the fake robot does not arm faults"
    )
    assert f["bus_trigger"]["type"] == "at_time"
    assert f["bus_trigger"]["at_s"] == pytest.approx(f["created_s"] + 500, abs=1e-6)
    assert f["trigger"] == {"type": "after", "after_s": 500.0}
    camera = svc.post("/api/v1/faults", {"kind": "camera_occlusion", "magnitude": 0.4, "duration_s": 1.0})
    assert camera.status_code == 201, camera.text  # camera faults are in the vocabulary, with a magnitude
    clear = svc.post("/api/v1/faults", {"kind": "clear"})
    assert clear.status_code == 201
    listed = [x["id"] for x in svc.get("/api/v1/faults").json()["data"]]
    assert {fid, f["id"], clear.json()["id"]} <= set(listed)
    assert svc.get("/api/v1/faults/f-none").status_code == 404


def test_robots_are_listed_from_liveliness(api_stack) -> None:
    svc, _ = api_stack
    robots = svc.get("/api/v1/robots").json()
    r1 = next(r for r in robots["data"] if r["robot_id"] == "r1")
    alive = {s["name"] for s in r1["services"] if s["alive"]}
    assert {"localization", "supervisor", "mission", "planner", "actuator"} <= alive
    # The fake robot's session is named "robot" too, so the stack is complete.
    assert r1["healthy"] and r1["missing"] == []
    assert svc.get("/api/v1/robots/r1").json()["robot_id"] == "r1"
    assert svc.get("/api/v1/robots/r9").json()["detail"] == "robot_not_found"


def test_telemetry_websocket_streams_frames_at_least_at_10_hz(api_stack) -> None:
    svc, _ = api_stack
    frames = []
    url = f"ws://127.0.0.1:{svc.port}/api/v1/telemetry/ws"
    with connect(url, open_timeout=10, additional_headers=AUTH) as ws:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.0:
            frames.append(json.loads(ws.recv(timeout=2.0)))
        wall = time.monotonic() - t0
    rate = len(frames) / wall
    assert rate >= 10.0, f"{rate:.1f} frames per second"
    last = frames[-1]
    assert last["type"] == "telemetry" and last["pose"] is not None and last["supervisor"]["mode"] == "RUN"
    assert frames[-1]["robot_s"] > frames[0]["robot_s"], "the frames carry the newest robot data"
    assert [f["seq"] for f in frames] == sorted(f["seq"] for f in frames)
    slow = svc.get("/api/v1/telemetry").json()
    assert set(slow) >= {"pose", "reference", "command", "measured", "wheel_speed_mps", "supervisor"}
    assert len(svc.get("/api/v1/telemetry/trail").json()["points"]) >= 1


def test_schemathesis_finds_no_server_error(api_stack, tmp_path) -> None:
    svc, _ = api_stack
    cancel_live(svc)
    cmd = [
        str(Path(sys.executable).with_name("schemathesis")),
        "run",
        f"{svc.base_url}/openapi.json",
        "--checks",
        "not_a_server_error",
        "--header",
        f"Authorization: Bearer {TOKEN}",
        "--max-examples",
        "25",
        "--phases",
        "examples,coverage,fuzzing",
        "--workers",
        "1",
        "--seed",
        "1",
        "--request-timeout",
        "10",
        "--generation-database",
        "none",
        "--no-color",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=150, cwd=tmp_path)
    assert proc.returncode == 0, f"schemathesis failed:\n{proc.stdout[-6000:]}\n{proc.stderr[-2000:]}"
