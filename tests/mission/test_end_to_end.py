"""The mission service with the real stack (robot, localization, planner, actuator, supervisor) over a router.

Each clock mode gets one stack for the module: lockstep (as fast as the machine allows) and real time at a
speed-up; the API and the dashboard must behave the same in both. ``goalreach demo`` runs to its end too.
Skipped until the planner and actuator services exist.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from collections.abc import Iterator

import pytest

from services.launcher import ProcessGroup, start_stack
from shared.net import free_port
from tests.conftest import settings_for
from tests.mission.conftest import (
    FFMAPS,
    NO_REAL_STACK,
    REAL_STACK,
    SHIPPED_FFMAPS,
    TOKEN,
    MissionService,
    have_maps,
    start_mission_service,
    wait_until,
)
from tests.mission.test_dashboard import launch, needs_chromium, save_screenshot, watch_badge

pytestmark = [
    pytest.mark.integration,
    pytest.mark.slow,
    pytest.mark.skipif(not REAL_STACK, reason=NO_REAL_STACK),
]
STACK = ("robot", "localization", "planner", "actuator", "supervisor")
# Two goals reached, the fault on arrival at the second, the third aborted: 1 m sides are enough for that.
GOALS = [{"x": 1.0, "y": 0.0}, {"x": 1.0, "y": 1.0}, {"x": 0.0, "y": 1.0}]
CLOCKS = {
    "lockstep": {"mode": "lockstep", "lockstep_timeout_s": 2.0},
    "realtime": {"mode": "realtime", "speed": 4.0},
}


# The demo comes first: it starts its own stack in lockstep (as fast as the machine allows), and the module's
# last real_stack (realtime: router, five services and the mission service) would otherwise run beside it.
@pytest.mark.skipif(not have_maps(SHIPPED_FFMAPS), reason="the demo runs the shipped feedforward maps")
def test_demo_runs_to_the_results_table_in_lockstep(tmp_path) -> None:
    port = free_port()
    env = {**os.environ, "GOALREACH_LOG_LEVEL": "WARNING"}
    cmd = [
        sys.executable,
        "-m",
        "services.cli",
        "demo",
        "--lockstep",
        "--exit-at-end",
        "--json",
        "--port",
        str(port),
        "--goals",
        "2,0",  # one goal: the demo's whole path (fault on arrival, safe return) at a third of the time
        # The stand-in: the demo's own path in 11 s instead of 91 s with the camera. Vision in the closed
        # loop has its own, shorter test (tests/experiments/test_closed_loop.py).
        "--localization",
        "standin",
        "--out",
        str(tmp_path),
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert out.returncode == 0, out.stderr[-4000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    # The default fault fires on arrival at the last goal, as in the paper's tables 7 and 8: the mission
    # completes, the supervisor brakes on the faulty pose after it, and the robot returns to the safe site.
    assert result["state"] == "completed", result
    states = [g["state"] for g in result["mission"]["goals"]]
    assert states == ["reached"], states
    assert result["mission"]["safe_site"]["state"] == "reached" and result["rmse_m"] <= 0.10
    assert (tmp_path / "mission.sqlite3").exists() and (tmp_path / "supervisor.log").exists()


@pytest.fixture(scope="module", params=sorted(CLOCKS))
def real_stack(request, tmp_path_factory) -> Iterator[tuple[str, MissionService]]:
    clock = request.param
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = settings_for(endpoint, clock=CLOCKS[clock], bus={"mode": "peer"}, log_level="INFO")
    out = tmp_path_factory.mktemp(f"stack-{clock}")
    group = ProcessGroup()
    try:
        start_stack(
            settings,
            group,
            router_listen=endpoint,
            services=STACK,
            service_args={"actuator": ["--maps", str(FFMAPS)]},
            log_dir=str(out),
        )
        svc = start_mission_service(
            group, endpoint, out / "mission.sqlite3", clock=CLOCKS[clock], bus={"mode": "peer"}
        )

        def up() -> bool:
            exited = group.first_exited()
            if exited is not None:
                name = exited[0]
                log = (out / f"{name}.log").read_text()[-2000:] if (out / f"{name}.log").exists() else ""
                pytest.fail(f"{name} exited with code {exited[1]}:\n{log}")
            return bool(svc.get("/api/v1/robots/r1").json().get("healthy"))

        wait_until(up, 90.0, "every service alive", poll_s=0.2)
        wait_until(lambda: svc.get("/api/v1/ready").status_code == 200, 30.0, "readiness")
        yield clock, svc
        svc.client.close()
    finally:
        group.stop()


def test_real_stack_mission_lifecycle_with_a_fault(real_stack) -> None:
    clock, svc = real_stack
    fault = {
        "kind": "pose_jump",
        "magnitude": 0.5,
        "duration_s": 0.25,
        "trigger": {"type": "at_goal", "at_goal_index": 1},
    }
    r = svc.post("/api/v1/missions", {"goals": GOALS, "faults": [fault]})
    assert r.status_code == 201, r.text
    mid = r.json()["id"]
    m = wait_until(
        lambda: (m := svc.mission(mid))["state"] in ("awaiting_ack", "completed", "failed") and m,
        400.0,
        f"{clock}: the safe site",
        poll_s=0.5,
    )
    assert m["state"] == "awaiting_ack", m
    assert [g["state"] for g in m["goals"]] == ["reached", "reached", "aborted"], m["goals"]
    # The results are the planner's goal events: the final pose and its distance to the goal.
    for g in [*m["goals"][:2], m["safe_site"]]:
        final = g["final"]
        assert final is not None and g["error_m"] == pytest.approx(
            math.hypot(final["x"] - g["x"], final["y"] - g["y"]), abs=1e-6
        ), g
    assert m["safe_site"]["state"] == "reached", m["safe_site"]
    f = svc.get(f"/api/v1/faults/{m['fault_ids'][0]}").json()
    assert f["detected"] and f["supervisor_reaction"][0]["reason"] == "pose_jump", f
    ack = svc.post("/api/v1/supervisor/acknowledge")
    assert ack.status_code in (200, 202), ack.text
    # The aborted goal was the last one: acknowledging ends the mission.
    m = wait_until(lambda: (m := svc.mission(mid))["state"] == "completed" and m, 60.0, "completed")
    errors = [g["error_m"] for g in [*m["goals"][:2], m["safe_site"]]]
    assert m["rmse_m"] == pytest.approx(math.sqrt(sum(e * e for e in errors) / 3)), errors
    frame = svc.get("/api/v1/telemetry").json()
    assert frame["measured"] is not None and frame["wheel_speed_mps"] is not None, (
        "actuator telemetry arrives"
    )


def submit_once_released(svc: MissionService, body: dict) -> str:
    """Submit ``body`` on the module's stack once the supervisor is free; the new mission's id.

    The last test's mission completed, and a completed mission stays watched: a localization fault after it
    (e.g. no pose for T_lost, 0.5 robot s or 125 wall ms at 4x, on a loaded machine) latches the supervisor
    again, and nothing but an acknowledge releases it. Waiting for the latch to go by itself waited in vain
    (seen: 60 s of ``latched``). As an operator would, the test acknowledges (refused while the robot still
    brakes: tried again) until a new mission is accepted.
    """
    accepted: list[str] = []

    def released_and_accepting() -> bool:
        if svc.get("/api/v1/supervisor").json()["latched"]:
            ack = svc.post("/api/v1/supervisor/acknowledge")
            assert ack.status_code in (200, 202, 409), ack.text
            return False
        r = svc.post("/api/v1/missions", body)
        assert r.status_code in (201, 409), r.text
        if r.status_code == 201:
            accepted.append(r.json()["id"])
        return bool(accepted)

    try:
        wait_until(released_and_accepting, 60.0, "released, and the mission accepted", poll_s=0.25)
    except AssertionError as err:
        log = svc.get("/api/v1/supervisor/transitions", params={"limit": 30}).json()["data"]
        rows = [(t["stamp_s"], t["mission_id"], t["to_mode"], t["reason"], t["detail"]) for t in log]
        raise AssertionError(f"{err}; supervisor transitions, newest first: {rows}") from None
    return accepted[0]


@needs_chromium
def test_real_stack_dashboard_shows_brake_then_safe_return_after_a_fault(real_stack, tmp_path) -> None:
    from playwright.sync_api import sync_playwright

    clock, svc = real_stack
    with sync_playwright() as p:
        browser = launch(p)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(svc.base_url + "/", timeout=30_000)
            # Without the token the page only polls; with it, it opens the live stream.
            page.wait_for_selector('#link[data-state="polling"]', timeout=20_000)
            page.fill("#token", TOKEN)
            page.dispatch_event("#token", "change")
            page.wait_for_selector('#link[data-state="up"]', timeout=20_000)
            mid = submit_once_released(svc, {"goals": [{"x": 0.0, "y": 4.0}]})
            # The reference is null until the planner has answered a pose.
            wait_until(
                lambda: (svc.get("/api/v1/telemetry").json()["reference"] or {}).get("v", 0.0) > 0.05,
                120.0,
                "moving",
            )
            page.select_option("#fault-kind", "pose_jump")
            page.fill("#fault-magnitude", "0.5")
            page.fill("#fault-duration", "0.25")
            page.select_option("#fault-trigger", "now")
            page.click("#btn-fault")
            watch_badge(page, ["BRAKE", "SAFE_RETURN"], 120_000)
            page.wait_for_function(
                "document.getElementById('mode-reason').textContent === 'safe_site_reached'", timeout=300_000
            )
            page.wait_for_timeout(1000)
            shot = save_screenshot(page, tmp_path, f"dashboard-real-{clock}.png")
            assert shot.stat().st_size > 10_000
            assert svc.mission(mid)["state"] == "awaiting_ack"
            page.click("#btn-ack")
            wait_until(lambda: svc.mission(mid)["state"] == "completed", 60.0, "completed after acknowledge")
        finally:
            browser.close()
