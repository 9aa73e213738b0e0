"""The dashboard's operator tools in headless Chromium (issue 16): the mission editor on the Leaflet map, the
health panel, alarms, the uPlot plots, HOLD and the replay of a recorded mission.

One stack serves the whole module (router, the real localization and supervisor, the fake robot of
conftest.py at 4x, the mission service) and one browser, with a fresh page per test. Each test starts from a
robot with no live mission and no latch (``settle``). The page's side of HOLD and of the replay is tested
with the service's answers played by the browser (``page.route``); the tests against the service's own
``POST /supervisor/hold``, ``GET /missions/{id}/history``, ``.../export.csv`` and ``.../export.mcap`` skip,
saying so, where the service answers 404 or 405 there.
"""

from __future__ import annotations

import json
import math
import re
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from services.launcher import ProcessGroup
from shared.keys import Topic
from shared.messages import Telemetry
from tests.mission.conftest import (
    TOKEN,
    FakeRobot,
    MissionService,
    bus_sessions,
    start_mission_service,
    start_router,
    start_service,
    wait_alive,
    wait_until,
)
from tests.mission.test_dashboard import CHROMIUM, launch, needs_chromium, save_screenshot

pytestmark = pytest.mark.integration
WEB = Path(__file__).resolve().parents[2] / "web"
VENDOR = WEB / "vendor"
ENDED = ("completed", "cancelled", "rejected", "failed")
SPEED = 4.0  # robot time per wall second: T_lost (0.5 robot s) is 125 wall ms, safe beside a browser
# Every vendored file and the version its header names (web/vendor/README.md lists the same).
VENDORED = {
    "leaflet-1.9.4/leaflet.js": "Leaflet 1.9.4",
    "leaflet-1.9.4/leaflet.css": None,
    "leaflet-1.9.4/LICENSE": "BSD 2-Clause",
    "uplot-1.6.32/uPlot.iife.min.js": "(v1.6.32)",
    "uplot-1.6.32/uPlot.min.css": None,
    "uplot-1.6.32/LICENSE": "MIT License",
}


@dataclass
class Stack:
    svc: MissionService
    fake: FakeRobot


@pytest.fixture(scope="module")
def stack(tmp_path_factory) -> Iterator[Stack]:
    """conftest's ``api_stack`` with the fake robot at 4x, for a module of browser tests.

    The services are told the speed (``clock.speed``): their robot-clock guard (shared/stamps.py) accepts
    robot time at up to twice the configured speed, so at the default 1x a 4x clock is refused for good as
    soon as a loaded machine stalls a service for half a second, and robot time stops.
    """
    clock = {"speed": SPEED}
    group = ProcessGroup()
    try:
        endpoint = start_router(group)
        start_service(group, "localization", endpoint, clock=clock)
        start_service(group, "supervisor", endpoint, clock=clock)
        with bus_sessions(endpoint, "robot", "planner", "actuator") as (robot, planner, actuator):
            fake = FakeRobot(robot, planner, actuator, speed=SPEED)
            fake.start()
            try:
                wait_alive(planner, {"localization", "supervisor"})
                db = tmp_path_factory.mktemp("dash") / "mission.sqlite3"
                svc = start_mission_service(group, endpoint, db, clock=clock)
                wait_until(lambda: svc.get("/api/v1/ready").status_code == 200, 20.0, "readiness")
                yield Stack(svc, fake)
                svc.client.close()
            finally:
                fake.stop()
    finally:
        group.stop()


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} is not installed")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = launch(p)
        try:
            yield b
        finally:
            b.close()


@dataclass
class Page:
    """A dashboard page and what it did: every request, page error and failed response."""

    page: object
    base_url: str
    requests: list[str] = field(default_factory=list)
    posts: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    responses: dict[str, int] = field(default_factory=dict)

    def check_clean(self) -> None:
        assert not self.errors, f"page errors: {self.errors}"
        external = [
            u for u in self.requests if not u.startswith(self.base_url) and not u.startswith("ws://127.0.0.1")
        ]
        assert not external, f"the dashboard made external requests: {external}"


@pytest.fixture
def dash(stack, browser) -> Iterator[Page]:
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    settle(stack.svc)
    page = context.new_page()
    p = Page(page, stack.svc.base_url)
    page.on("request", lambda r: p.requests.append(r.url))
    page.on("request", lambda r: p.posts.append(r.url) if r.method == "POST" else None)
    page.on("pageerror", lambda e: p.errors.append(str(e)))
    page.on("response", lambda r: p.responses.__setitem__(r.url, r.status))
    page.goto(f"{stack.svc.base_url}/#token={TOKEN}", timeout=30_000)
    page.wait_for_selector('#link[data-state="up"]', timeout=20_000)
    page.wait_for_function("window.goalreach !== undefined", timeout=20_000)
    try:
        yield p
    finally:
        context.close()  # the next test's setup settles the robot


def settle(svc: MissionService) -> None:
    """Leave the robot free for the next test: no live mission, no latch (a HOLD, a safe return), no brake.

    A latch is acknowledged (refused while the robot still brakes: tried again) and a live mission
    cancelled, until neither is left. The tests end their missions with a cancel, not a completion: the
    supervisor keeps watching a completed mission, and a latch after it (a pose a loaded machine delivered
    late) can be neither acknowledged (409 no_active_mission) nor replaced by a new mission (409
    supervisor_latched).
    """
    seen: list[object] = []

    def free() -> bool:
        sup = svc.get("/api/v1/supervisor").json()
        live = [m for m in svc.get("/api/v1/missions").json()["data"] if m["state"] not in ENDED]
        seen[:] = [
            {k: sup.get(k) for k in ("mode", "reason", "latched", "mission_id", "stamp_s")},
            [(m["id"], m["state"]) for m in live],
        ]
        if sup["latched"]:
            ack = svc.post("/api/v1/supervisor/acknowledge")
            if ack.status_code == 409 and ack.json()["detail"] == "no_active_mission" and not live:
                raise AssertionError(f"the supervisor is latched and the API cannot release it: {seen}")
        for m in live:
            if m["state"] != "cancelling":
                svc.post(f"/api/v1/missions/{m['id']}/cancel")
        return not sup["latched"] and not live and sup["mode"] in ("RUN", "WARNING")

    try:
        wait_until(free, 60.0, "no live mission and no latch", poll_s=0.25)
    except AssertionError as err:
        rows = svc.get("/api/v1/supervisor/transitions", params={"limit": 200}).json()["data"]
        log = [
            (t["stamp_s"], t["mission_id"], t["to_mode"], t["reason"], t["detail"])
            for t in rows
            if t["reason"] != "acknowledge_rejected"
        ][:15]
        recent = [(m["id"], m["state"], m["reason"]) for m in svc.get("/api/v1/missions").json()["data"][:3]]
        raise AssertionError(
            f"{err}; supervisor and live missions: {seen}; missions: {recent}; transitions: {log}"
        ) from None


def robot_pose(svc: MissionService) -> dict:
    pose = wait_until(lambda: svc.get("/api/v1/telemetry").json()["pose"], 10.0, "a pose")
    assert isinstance(pose, dict)
    return pose


def submit(svc: MissionService, goals: list[tuple[float, float]], safe: tuple[float, float], **extra) -> dict:
    body = {"goals": [{"x": x, "y": y} for x, y in goals], "safe_site": {"x": safe[0], "y": safe[1]}, **extra}
    r = svc.post("/api/v1/missions", body)
    assert r.status_code == 201, r.text
    return r.json()


def show(page, points: list[tuple[float, float]]) -> None:
    """Frame the map on these world points (the page's own Fit, through window.goalreach)."""
    page.evaluate("pts => window.goalreach.map.fit(pts)", [list(p) for p in points])
    page.wait_for_timeout(100)


def screen_xy(page, x: float, y: float) -> tuple[float, float]:
    """Where world point (x, y) m is on the screen: the map's own projection plus the map's box."""
    box = page.locator("#map").bounding_box()
    p = page.evaluate("([x, y]) => window.goalreach.map.toContainer(x, y)", [x, y])
    return box["x"] + p["x"], box["y"] + p["y"]


def scale_bar_px_per_m(page) -> float:
    """Pixels per metre read off Leaflet's scale bar (its width and its label, e.g. '5 m')."""
    bar = page.locator(".leaflet-control-scale-line")
    label = bar.inner_text().strip()
    m = re.fullmatch(r"([\d.]+) (m|km)", label)
    assert m, f"the scale bar says {label!r}, not metres"
    metres = float(m.group(1)) * (1000.0 if m.group(2) == "km" else 1.0)
    width = page.evaluate(
        "() => document.querySelector('.leaflet-control-scale-line').getBoundingClientRect().width"
    )
    return width / metres


def draft_rows(page) -> int:
    return page.locator("#draft-goals tbody tr").count()


# --- the page itself ---------------------------------------------------------------------------


def test_vendored_libraries_are_the_minified_dist_files_with_their_licenses() -> None:
    for rel, marker in VENDORED.items():
        path = VENDOR / rel
        assert path.is_file(), f"{rel} is not vendored"
        if marker:
            assert marker in path.read_text()[:400], f"{rel} does not start with {marker!r}"
    for lib in ("leaflet-1.9.4", "uplot-1.6.32"):
        assert (VENDOR / lib / "LICENSE").is_file(), f"{lib} has no LICENSE"
    # Minified: a handful of very long lines, not the source build.
    for rel in ("leaflet-1.9.4/leaflet.js", "uplot-1.6.32/uPlot.iife.min.js"):
        lines = (VENDOR / rel).read_text().splitlines()
        assert len(lines) < 20, f"{rel} is not the minified dist file ({len(lines)} lines)"


def test_the_dashboards_own_files_refer_to_nothing_outside_the_service() -> None:
    # The vendored files carry their project's address in a licence comment; what they load is checked in
    # the browser (below). Everything else under web/ names no other host at all.
    for path in sorted(WEB.rglob("*")):
        if not path.is_file() or VENDOR in path.parents:
            continue
        urls = [
            u for u in re.findall(r"(?:https?:)?//[\w.-]+\.\w+", path.read_text()) if "www.w3.org" not in u
        ]
        assert not urls, f"{path.relative_to(WEB)} refers to external resources: {urls}"


@needs_chromium
def test_the_page_loads_leaflet_and_uplot_from_the_service_and_requests_nothing_else(stack, dash) -> None:
    page = dash.page
    assert page.evaluate("window.L.version") == "1.9.4"
    assert page.evaluate("typeof window.uPlot") == "function"
    for rel in (
        "leaflet-1.9.4/leaflet.js",
        "leaflet-1.9.4/leaflet.css",
        "uplot-1.6.32/uPlot.iife.min.js",
        "uplot-1.6.32/uPlot.min.css",
    ):
        url = f"{stack.svc.base_url}/vendor/{rel}"
        assert dash.responses.get(url) == 200, f"{url} answered {dash.responses.get(url)}"
    assert page.locator("#plots .uplot").count() == 5, "five uPlot charts"
    assert page.locator(".leaflet-control-scale-line").inner_text().strip().endswith(" m")
    # The world layer lives in Leaflet's overlay pane with the ids the first dashboard test relies on.
    for sel in ("#goals", "#safety-circle", "#trail", "#robot", "#safe-site"):
        assert page.locator(f".leaflet-overlay-pane #map-world {sel}").count() == 1, sel
    page.wait_for_selector("#robot[visibility=visible]", timeout=10_000)
    # Zooming in with the control changes the scale bar and keeps every request on the service.
    before = scale_bar_px_per_m(page)
    page.click(".leaflet-control-zoom-in")
    page.wait_for_timeout(500)
    assert scale_bar_px_per_m(page) == pytest.approx(2 * before, rel=0.35)
    dash.check_clean()


# --- the mission editor ------------------------------------------------------------------------


@needs_chromium
def test_a_mission_clicked_on_the_map_is_created_with_its_goals_where_clicked(stack, dash, tmp_path) -> None:
    page, svc = dash.page, stack.svc
    pose = robot_pose(svc)
    rx, ry = pose["x"], pose["y"]
    wanted = [(rx, ry + 2.0), (rx + 1.5, ry + 3.5), (rx - 1.0, ry + 5.0), (rx + 2.0, ry + 6.0)]
    show(page, [(rx - 4, ry - 2), (rx + 4, ry + 8)])
    page.check("#edit-mode")
    clicks = []
    for x, y in wanted:
        sx, sy = screen_xy(page, x, y)
        clicks.append((sx, sy))
        page.mouse.click(sx, sy)
    assert draft_rows(page) == 4, "one row per click"
    ppm = scale_bar_px_per_m(page)
    got = page.evaluate("window.goalreach.editor.draft().goals")
    # Clicked where asked, to the pixel, and metric: screen distance / scale bar = distance in metres;
    # a click higher on the screen is further north (+y).
    for (x, y), g in zip(wanted, got, strict=True):
        assert abs(g["x"] - x) <= 1.5 / ppm + 0.01 and abs(g["y"] - y) <= 1.5 / ppm + 0.01, (g, x, y)
    (ax, ay), (bx, by) = clicks[0], clicks[2]
    d_px = math.hypot(bx - ax, by - ay)
    d_m = math.hypot(got[2]["x"] - got[0]["x"], got[2]["y"] - got[0]["y"])
    assert d_px / ppm == pytest.approx(d_m, rel=0.05), "the scale bar and the clicks agree"
    assert by < ay and got[2]["y"] > got[0]["y"], "north is up"

    # Remove the last goal with a right-click on its marker.
    page.click('.draft-goal[data-index="3"]', button="right")
    assert draft_rows(page) == 3
    # Drag goal 1 by (+40, +20) screen px: east and south.
    sx, sy = screen_xy(page, *wanted[1])
    page.mouse.move(sx, sy)
    page.mouse.down()
    page.mouse.move(sx + 20, sy + 10, steps=4)
    page.mouse.move(sx + 40, sy + 20, steps=4)
    page.mouse.up()
    moved = (wanted[1][0] + 40 / ppm, wanted[1][1] - 20 / ppm)
    # Drag the safe site (S) to just behind the robot.
    safe = (rx - 1.0, ry - 1.0)
    s0 = page.locator(".draft-safe").bounding_box()
    page.mouse.move(s0["x"] + s0["width"] / 2, s0["y"] + s0["height"] / 2)
    page.mouse.down()
    tx, ty = screen_xy(page, *safe)
    page.mouse.move(tx, ty, steps=8)
    page.mouse.up()
    assert draft_rows(page) == 3, "a drag adds no goal"
    # Mission settings, one goal with its own failure policy.
    page.fill("#goal-tol", "0.3")
    page.select_option("#on-failure", "hold")
    page.select_option('#draft-goals tbody tr[data-index="2"] .draft-policy', "safe_return")
    own_tol = page.locator('#draft-goals tbody tr[data-index="1"] .draft-tol')
    own_tol.fill("0.25")
    own_tol.dispatch_event("change")
    page.select_option("#planner", "baseline")
    page.fill("#draft-name", "drawn on the map")
    assert page.get_attribute("#editor", "data-valid") == "true", page.inner_text("#draft-problems")
    save_screenshot(page, tmp_path, "dashboard-editor-draft.png")
    page.click("#btn-submit-draft")
    page.wait_for_selector('#status[data-kind="ok"]', timeout=10_000)

    m = svc.get("/api/v1/missions").json()["data"][0]
    assert m["name"] == "drawn on the map"
    tol_m = 1.5 / ppm + 0.02
    expected = [wanted[0], moved, wanted[2]]
    assert len(m["goals"]) == 3, m["goals"]
    for g, (x, y) in zip(m["goals"], expected, strict=True):
        assert abs(g["x"] - x) <= tol_m and abs(g["y"] - y) <= tol_m, (
            f"goal {g['index']} at {g['x']}, {g['y']}; clicked {x}, {y}"
        )
    site = m["safe_site"]
    assert abs(site["x"] - safe[0]) <= tol_m and abs(site["y"] - safe[1]) <= tol_m, site
    assert m["goal_tol_m"] == pytest.approx(0.3)
    assert m["on_failure"] == "hold"
    assert [g["on_failure"] for g in m["goals"]] == [None, None, "safe_return"]
    assert [g["goal_tol_m"] for g in m["goals"]] == [None, 0.25, None], "goal 1 has its own tolerance"
    assert m["planner"] == "baseline"
    # The map shows the submitted mission's goals, as the live view did before the editor.
    page.wait_for_function("document.querySelectorAll('#goals circle').length === 3", timeout=10_000)
    dash.check_clean()


@needs_chromium
def test_the_draft_is_checked_against_the_services_schema_before_it_can_be_submitted(stack, dash) -> None:
    page, svc = dash.page, stack.svc
    schema = svc.get("/openapi.json").json()["components"]["schemas"]["MissionCreate"]["properties"]
    limits = page.evaluate("window.goalreach.editor.limits")
    assert limits["tolMax"] == schema["goal_tol_m"]["maximum"]
    assert limits["maxGoals"] == schema["goals"]["maxItems"]
    assert limits["nameMax"] == schema["name"]["maxLength"]
    assert limits["missionAreaM"] == svc.get("/api/v1/health").json()["mission_area_m"]

    def problems(level: str = "error") -> list[str]:
        return page.locator(f'#draft-problems li[data-level="{level}"]').all_inner_texts()

    def blocked() -> bool:
        return page.is_disabled("#btn-submit-draft")

    assert blocked() and any("at least 1 goal" in p for p in problems()), problems()
    pose = robot_pose(svc)
    show(page, [(pose["x"] - 4, pose["y"] - 2), (pose["x"] + 4, pose["y"] + 8)])
    page.check("#edit-mode")
    page.mouse.click(*screen_xy(page, pose["x"], pose["y"] + 3))
    page.mouse.click(*screen_xy(page, pose["x"] + 2, pose["y"] + 5))
    assert not blocked(), problems()
    got = page.evaluate("window.goalreach.editor.draft().goals")

    def type_goal(index: int, axis: str, value: object) -> None:
        cell = page.locator(f'#draft-goals tbody tr[data-index="{index}"] .draft-{axis}')
        cell.fill(str(value))
        cell.dispatch_event("change")

    type_goal(1, "x", got[0]["x"] + 0.05)
    type_goal(1, "y", got[0]["y"] + 0.05)
    assert not blocked(), problems()
    assert any("within the tolerance of goal 0" in p for p in problems("warning")), (
        "close goals warn, do not block"
    )
    for bad in ("0", "-1", "5.01", "6"):
        page.fill("#goal-tol", bad)
        assert blocked() and any("tolerance" in p for p in problems()), (bad, problems())
    page.fill("#goal-tol", "5")
    assert not blocked(), problems()
    page.fill("#goal-tol", "0.1")
    # A goal's own tolerance has the same bounds; empty means the mission's.
    for bad in ("0", "5.5"):
        type_goal(0, "tol", bad)
        assert blocked() and any("goal 0: its tolerance" in p for p in problems()), (bad, problems())
    type_goal(0, "tol", "")
    assert not blocked(), problems()
    # A coordinate beyond the schema's bound, typed into the table.
    type_goal(1, "x", 20000)
    assert blocked() and any("goal 1: x = 20000" in p for p in problems()), problems()
    type_goal(1, "x", pose["x"] + 1)
    assert not blocked(), problems()
    # A fault armed with the mission must name one of its goals.
    page.select_option("#fault-trigger", "at_goal")
    page.fill("#fault-goal", "5")
    page.check("#draft-with-fault")
    assert blocked() and any("fault" in p for p in problems()), problems()
    page.fill("#fault-goal", "1")
    page.dispatch_event("#fault-goal", "change")
    assert not blocked(), problems()
    page.uncheck("#draft-with-fault")
    # The name field itself stops at the schema's maxLength.
    page.fill("#draft-name", "x" * 65)
    assert len(page.input_value("#draft-name")) == schema["name"]["maxLength"] and not blocked()
    assert not [u for u in dash.posts if u.endswith("/missions")], "nothing was submitted"
    dash.check_clean()


# --- health and alarms -------------------------------------------------------------------------


@needs_chromium
def test_the_health_panel_lists_every_service_with_its_liveliness_and_stream_age(stack, dash) -> None:
    page, svc = dash.page, stack.svc
    robot = svc.get("/api/v1/robots").json()["data"][0]
    names = [s["name"] for s in robot["services"]]
    block = f'#health .robot-health[data-robot="{robot["robot_id"]}"]'
    page.wait_for_selector(block, timeout=10_000)
    shown = page.eval_on_selector_all(
        f"{block} tbody tr", "rows => rows.map(r => [r.dataset.service, r.dataset.alive])"
    )
    assert [n for n, _ in shown] == names
    assert all(alive == "true" for _, alive in shown), shown
    # The streams the service watches show their age in wall seconds (the supervisor's, at least).
    page.wait_for_function(
        f"document.querySelector('{block} tr[data-service=\"supervisor\"] .age').textContent.endsWith(' s')",
        timeout=10_000,
    )
    dash.check_clean()


@needs_chromium
def test_an_injected_fault_raises_an_alarm_and_a_toast_and_is_acknowledged_from_the_list(
    stack, dash, tmp_path
) -> None:
    page, svc = dash.page, stack.svc
    assert not page.is_checked("#alarm-sound"), "the beep is off by default"
    page.check("#alarm-sound")  # a user gesture: the WebAudio context may start
    pose = robot_pose(svc)
    # Two goals: after the acknowledge the mission resumes at the second (and the test cancels it).
    m = submit(svc, [(pose["x"], pose["y"] + 30.0), (pose["x"], pose["y"] + 40.0)], (pose["x"], pose["y"]))
    wait_until(
        lambda: svc.get("/api/v1/supervisor").json()["mission_id"] == m["id"] and svc.mode() == "RUN",
        20.0,
        "RUN",
    )
    page.wait_for_selector('#mode-badge[data-mode="RUN"]', timeout=20_000)
    page.select_option("#fault-kind", "pose_jump")
    page.fill("#fault-magnitude", "0.5")
    page.fill("#fault-duration", "0.25")
    page.select_option("#fault-trigger", "now")
    page.click("#btn-fault")
    page.wait_for_selector('#alarms li[data-kind="brake"]', timeout=20_000)
    page.wait_for_selector('#toasts .toast[data-kind="brake"]', state="attached", timeout=5_000)
    assert "pose_jump" in page.inner_text('#alarms li[data-kind="brake"]')
    page.wait_for_selector('#alarms li[data-kind="latched"][data-state="active"] .alarm-ack', timeout=20_000)
    assert page.get_attribute("#alarm-count", "data-count") != "0"
    wait_until(
        lambda: svc.get("/api/v1/supervisor").json()["reason"] == "safe_site_reached",
        60.0,
        "back at the safe site",
    )
    save_screenshot(page, tmp_path, "dashboard-alarm.png")
    page.click('#alarms li[data-kind="latched"] .alarm-ack')
    try:
        page.wait_for_selector('#alarms li[data-kind="latched"]:not([data-state="active"])', timeout=10_000)
    except Exception:
        raise AssertionError(f"{page.inner_text('#alarms')}; {svc.mission(m['id'])}") from None
    wait_until(lambda: not svc.get("/api/v1/supervisor").json()["latched"], 20.0, "the latch released")
    page.click('#alarms li[data-kind="brake"] .alarm-dismiss')
    assert page.get_attribute('#alarms li[data-kind="brake"]', "data-state") == "dismissed"
    dash.check_clean()


# --- plots -------------------------------------------------------------------------------------


@needs_chromium
def test_the_live_plots_show_the_wheels_and_rho_and_pause(stack, dash) -> None:
    page, svc, fake = dash.page, stack.svc, stack.fake
    # The fake robot has no actuator: play its 20 Hz tracking summary (the robot at rest, as it is).
    tel = fake.actuator_bus.publisher(Topic.TELEMETRY)
    stop = threading.Event()

    def publish() -> None:
        while not stop.wait(0.05):
            tel.put(
                Telemetry(
                    stamp_s=fake.t_s,
                    v_ref_mps=0.0,
                    omega_ref_radps=0.0,
                    v_meas_mps=0.0,
                    omega_meas_radps=0.0,
                    wheel_speed_mps=(0.21, 0.22, 0.23, 0.24),
                    u=(0.1, 0.2, 0.3, 0.4),
                    chi_hat=(1.0, 1.0, 1.0, 1.0),
                )
            )

    publisher = threading.Thread(target=publish, daemon=True)
    publisher.start()
    try:
        check_live_plots(page, svc)
    finally:
        stop.set()
        publisher.join(timeout=2.0)
    dash.check_clean()


def check_live_plots(page, svc: MissionService) -> None:
    page.locator("#plot-wheels").scroll_into_view_if_needed()  # charts out of view are not redrawn
    page.wait_for_function("window.goalreach.plots.live.ws3.includes(0.24)", timeout=15_000)
    page.wait_for_function("window.goalreach.plots.charts[3].plot.data[4].includes(0.24)", timeout=5_000)
    rho = page.evaluate("window.goalreach.plots.charts[4].plot.data")
    assert rho[2] and set(rho[2]) == {0.85}, "the rho_warn line"
    # Pause freezes the charts while the frames keep being recorded; Resume catches up.
    page.click("#plots-pause")
    assert page.get_attribute("#plots", "data-paused") == "true"
    frozen = page.evaluate("window.goalreach.plots.charts[0].plot.data[0].length")
    # Hover over the newest samples (the right edge): the legend shows the values under the cursor.
    over = page.locator("#plot-wheels .u-over").bounding_box()
    page.mouse.move(over["x"] + over["width"] - 2, over["y"] + over["height"] / 2)
    page.wait_for_timeout(200)
    legend = page.inner_text("#plot-wheels .u-legend")
    assert "RR m/s" in legend and "0.240" in legend and "0.400" in legend, legend
    assert not page.inner_text("#plot-wheels .u-legend .u-series:first-child .u-value").startswith("-"), (
        "the time"
    )
    live0 = page.evaluate("window.goalreach.plots.live.t.length")
    page.wait_for_timeout(1500)
    assert page.evaluate("window.goalreach.plots.charts[0].plot.data[0].length") == frozen
    assert page.evaluate("window.goalreach.plots.live.t.length") > live0
    page.click("#plots-pause")
    page.wait_for_function(
        f"window.goalreach.plots.charts[0].plot.data[0].length !== {frozen}", timeout=5_000
    )
    assert svc.get("/api/v1/health").status_code == 200


# --- HOLD and replay, the page's side (the service's answers played by the browser) ----------------


def synthetic_history(mission_id: str) -> dict:
    """A mission history in the shape of GET /missions/{id}/history: 10 robot s straight north at 0.5 m/s,
    a BRAKE at t = 15 s and the safe return from t = 16 s; the first sample has no pose yet."""
    samples = []
    for i in range(101):
        t = round(10.0 + 0.1 * i, 3)
        mode = "RUN" if t < 15.0 else "BRAKE" if t < 16.0 else "SAFE_RETURN"
        v = 0.5 if mode == "RUN" else 0.0
        samples.append(
            {
                "t": t,
                "x": None if i == 0 else 0.0,
                "y": None if i == 0 else round(0.05 * i, 3),
                "theta": math.pi / 2,
                "v_ref": 0.5,
                "omega_ref": 0.0,
                "v_cmd": v,
                "omega_cmd": 0.0,
                "v_meas": v * 0.9,
                "omega_meas": 0.0,
                "wheel_speed_mps": [v, v, v, v],
                "u": [v / 2] * 4,
                "mode": mode,
                "rho": round(0.05 * i / 6, 4),
                "E": round(0.05 * i / 2, 4),
                "O": 3.0,
                # The segment's circle until the safe return's last stretch, which has none recorded.
                "circle_x": 0.0 if i < 90 else None,
                "circle_y": 2.5 if i < 90 else None,
            }
        )
    transitions = [
        {
            "stamp_s": 15.0,
            "from_mode": "RUN",
            "to_mode": "BRAKE",
            "reason": "pose_jump",
            "detail": "0.5 m",
            "goal_index": 0,
        },
        {
            "stamp_s": 16.0,
            "from_mode": "BRAKE",
            "to_mode": "SAFE_RETURN",
            "reason": "braked_to_rest",
            "detail": "",
            "goal_index": 0,
        },
    ]
    return {
        "mission_id": mission_id,
        "samples": samples,
        "transitions": transitions,
        "goals": [{"index": 0, "x": 0.0, "y": 6.0, "state": "aborted"}],
    }


@needs_chromium
def test_the_replay_plays_a_missions_history_with_slider_play_and_transitions(stack, dash) -> None:
    page, svc = dash.page, stack.svc
    pose = robot_pose(svc)
    m = submit(svc, [(pose["x"], pose["y"] + 30.0)], (pose["x"], pose["y"]), name="replayed")
    svc.post(f"/api/v1/missions/{m['id']}/cancel")
    asked: list[str] = []

    def answer(route) -> None:
        asked.append(route.request.url)
        route.fulfill(
            status=200, content_type="application/json", body=json.dumps(synthetic_history(m["id"]))
        )

    page.route("**/missions/*/history*", answer)
    row = f'#missions tbody tr[data-id="{m["id"]}"] .replay-btn'
    page.wait_for_selector(row, timeout=10_000)
    page.click(row)
    page.wait_for_selector('#replay[data-state="ready"]', timeout=10_000)
    assert asked and asked[0].endswith(f"/missions/{m['id']}/history?max_samples=5000"), asked
    assert page.get_attribute("#replay-slider", "max") == "100"
    assert page.inner_text("#plots-source") == "replay"
    assert page.evaluate("window.goalreach.plots.charts[0].plot.data[0].length") == 101
    assert page.evaluate("window.goalreach.plots.charts[4].plot.data[1][100]") == pytest.approx(
        0.8333, abs=1e-3
    )

    def robot_at() -> tuple[float, float]:
        transform = page.get_attribute("#robot", "transform")
        x, y = re.match(r"translate\(([-\d.e]+) ([-\d.e]+)\)", transform).groups()
        return float(x), float(y)

    page.locator("#replay-slider").fill("100")
    assert robot_at() == pytest.approx((0.0, 5.0))
    assert page.get_attribute("#replay-mode", "data-mode") == "SAFE_RETURN"
    assert page.get_attribute("#safety-circle", "visibility") == "hidden", "no circle recorded at the end"
    page.locator("#replay-slider").fill("50")
    assert robot_at() == pytest.approx((0.0, 2.5))
    circle = [page.get_attribute("#safety-circle", a) for a in ("visibility", "cx", "cy", "r")]
    assert circle == ["visible", "0", "2.5", "3"], "the supervisor's circle of that moment"
    assert page.get_attribute("#replay-mode", "data-mode") == "BRAKE"
    assert "t 15.00 s" in page.inner_text("#replay-time")
    # The trail grows with the replay's time; the whole path stays drawn beneath it.
    assert len(page.get_attribute("#trail", "points").split()) == 50
    assert len(page.get_attribute("#replay-path", "points").split()) == 100
    # A transition of the list seeks to it.
    page.click('#replay-transitions li[data-mode="SAFE_RETURN"]')
    assert page.input_value("#replay-slider") == "60"
    # Play runs robot time forward (5x by default); Pause stops it.
    page.locator("#replay-slider").fill("0")
    page.click("#replay-play")
    assert page.get_attribute("#replay", "data-playing") == "true"
    page.wait_for_function("Number(document.getElementById('replay-slider').value) >= 10", timeout=10_000)
    page.click("#replay-play")
    assert page.get_attribute("#replay", "data-playing") == "false"
    stopped = page.input_value("#replay-slider")
    page.wait_for_timeout(300)
    assert page.input_value("#replay-slider") == stopped
    base = f"/api/v1/robots/{m['robot_id']}/missions/{m['id']}"
    assert page.get_attribute("#export-csv", "href") == f"{base}/export.csv"
    assert page.get_attribute("#export-mcap", "href") == f"{base}/export.mcap"
    page.click("#replay-close")
    assert page.is_hidden("#replay") and page.inner_text("#plots-source") == "live"
    page.wait_for_function(
        "document.getElementById('replay-path').getAttribute('points') === ''", timeout=5_000
    )
    dash.check_clean()


@needs_chromium
def test_the_hold_button_sends_the_operators_reason_and_is_not_a_cancel(stack, dash) -> None:
    page, svc = dash.page, stack.svc
    if not hold_available(svc):
        # The service without the endpoint: the page says so instead of failing silently.
        page.click("#btn-hold")
        page.wait_for_selector('#status[data-kind="error"]', timeout=10_000)
        assert "no HOLD yet" in page.inner_text("#status")
    sent: list[dict] = []

    def answer(route) -> None:
        sent.append(json.loads(route.request.post_data or "null"))
        sup = svc.get("/api/v1/supervisor").json()
        route.fulfill(
            status=202,
            content_type="application/json",
            body=json.dumps({**sup, "mode": "BRAKE", "reason": "operator_hold", "latched": True}),
        )

    page.route("**/supervisor/hold", answer)
    page.select_option("#hold-code", "person")
    page.fill("#hold-detail", "someone on the track")
    page.click("#btn-hold")
    page.wait_for_selector('#status[data-kind="ok"]', timeout=10_000)
    assert sent == [{"code": "person", "detail": "someone on the track"}]
    assert page.inner_text("#status") == "hold: ok - BRAKE (operator_hold)"
    assert not [u for u in dash.posts if u.endswith("/cancel")], "HOLD is not a cancel"
    dash.check_clean()


# --- HOLD (backend being added) ----------------------------------------------------------------


def at_rest(svc: MissionService) -> bool:
    cmd = svc.get("/api/v1/telemetry").json()["command"]
    return cmd is not None and abs(cmd["v"]) < 1e-6 and abs(cmd["omega"]) < 1e-6


def hold_available(svc: MissionService) -> bool:
    # An invalid reason code: a service with the endpoint answers 422 and holds nothing.
    r = svc.post("/api/v1/supervisor/hold", {"code": "not-a-reason-code", "detail": "probe"})
    return r.status_code not in (404, 405)


@needs_chromium
def test_hold_brakes_the_robot_and_acknowledge_releases_it(stack, dash) -> None:
    page, svc = dash.page, stack.svc
    if not hold_available(svc):
        pytest.skip("POST /api/v1/supervisor/hold answers 404/405: the mission service has no HOLD yet")
    pose = robot_pose(svc)
    m = submit(svc, [(pose["x"], pose["y"] + 30.0)], (pose["x"], pose["y"]))
    wait_until(
        lambda: svc.get("/api/v1/supervisor").json()["mission_id"] == m["id"] and svc.mode() == "RUN",
        20.0,
        "RUN",
    )
    page.select_option("#hold-code", "obstacle")
    page.fill("#hold-detail", "a box on the track")
    page.click("#btn-hold")
    page.wait_for_selector('#status[data-kind="ok"]', timeout=10_000)
    assert page.inner_text("#status").startswith("hold: ok")
    wait_until(
        lambda: svc.get("/api/v1/supervisor").json()["reason"] == "operator_hold", 10.0, "operator_hold"
    )
    page.wait_for_function(
        "document.getElementById('mode-reason').textContent === 'operator_hold'", timeout=10_000
    )
    page.wait_for_selector('#alarms li[data-kind="hold"]', timeout=10_000)
    assert svc.mission(m["id"])["state"] not in ENDED, "HOLD is not a cancel"
    # The hold is released once the robot has stopped (an acknowledge while it brakes is refused, and the
    # operator presses again): the mission goes on where the hold paused it.
    wait_until(lambda: at_rest(svc), 20.0, "the robot at rest")

    def released() -> bool:
        if svc.get("/api/v1/supervisor").json()["latched"]:
            page.click("#btn-ack")
            page.wait_for_selector('#status:not([data-kind=""])', timeout=10_000)
            return False
        return svc.mission(m["id"])["state"] == "running"

    wait_until(released, 30.0, "the hold released and the mission running", poll_s=1.0)
    assert page.inner_text("#status").startswith("acknowledge: ok"), page.inner_text("#status")
    dash.check_clean()


# --- replay and exports (backend being added) --------------------------------------------------


@pytest.fixture(scope="module")
def finished_mission(stack) -> dict:
    """A short completed mission of the shared stack (its history is what the replay plays)."""
    svc = stack.svc
    settle(svc)
    pose = robot_pose(svc)
    # One metre is some 30 samples of 10 Hz robot time: more than the replay test needs (10, and a slider
    # that plays past 3), at half the drive of the two goals it had.
    m = submit(svc, [(pose["x"], pose["y"] + 1.0)], (pose["x"], pose["y"]), name="for replay")
    wait_until(lambda: svc.mission(m["id"])["state"] in ENDED, 60.0, "the mission to end")
    # Replace the completed mission that the supervisor keeps watching by one that is cancelled (settle).
    pose = robot_pose(svc)
    submit(svc, [(pose["x"], pose["y"] + 30.0)], (pose["x"], pose["y"]), name="parking")
    settle(svc)
    return svc.mission(m["id"])


def history_or_skip(svc: MissionService, mission_id: str) -> dict:
    r = svc.get(f"/api/v1/missions/{mission_id}/history", params={"max_samples": 5000})
    # No route: the static files answer (FastAPI's plain "Not Found"); a route would name its error.
    missing = r.status_code in (404, 405) and r.json().get("detail") in ("Not Found", "Method Not Allowed")
    if missing:
        pytest.skip(f"GET /api/v1/missions/{{id}}/history answers {r.status_code}: no mission history yet")
    assert r.status_code == 200, r.text
    return r.json()


@needs_chromium
def test_a_finished_mission_is_replayed_on_the_map_with_a_slider_and_play(
    stack, dash, finished_mission
) -> None:
    page, svc = dash.page, stack.svc
    mid = finished_mission["id"]
    history = history_or_skip(svc, mid)
    samples = [s for s in history["samples"] if s["t"] is not None]
    assert len(samples) > 10, "the mission recorded samples"
    page.wait_for_selector(f'#missions tbody tr[data-id="{mid}"] .replay-btn', timeout=10_000)
    page.click(f'#missions tbody tr[data-id="{mid}"] .replay-btn')
    page.wait_for_selector('#replay[data-state="ready"]', timeout=10_000)
    assert page.get_attribute("#replay-slider", "max") == str(len(samples) - 1)
    assert page.inner_text("#plots-source") == "replay"
    assert page.evaluate("window.goalreach.plots.charts[0].plot.data[0].length") == len(samples)
    # The slider's end: the robot stands where the last sample put it.
    page.locator("#replay-slider").fill(str(len(samples) - 1))
    last = [s for s in samples if s["x"] is not None][-1]
    transform = page.get_attribute("#robot", "transform")
    x, y = map(float, re.match(r"translate\(([-\d.e]+) ([-\d.e]+)\)", transform).groups())
    assert abs(x - last["x"]) < 1e-6 and abs(y - last["y"]) < 1e-6, (transform, last)
    # Play from the start moves the slider; pause stops it.
    page.locator("#replay-slider").fill("0")
    page.click("#replay-play")
    assert page.get_attribute("#replay", "data-playing") == "true"
    page.wait_for_function("Number(document.getElementById('replay-slider').value) > 3", timeout=10_000)
    page.click("#replay-play")
    assert page.get_attribute("#replay", "data-playing") == "false"
    base = f"/api/v1/robots/{finished_mission['robot_id']}/missions/{mid}"
    assert page.get_attribute("#export-csv", "href") == f"{base}/export.csv"
    assert page.get_attribute("#export-mcap", "href") == f"{base}/export.mcap"
    page.click("#replay-close")
    assert page.is_hidden("#replay") and page.inner_text("#plots-source") == "live"
    dash.check_clean()


def test_the_export_links_download_the_mission(stack, finished_mission) -> None:
    svc = stack.svc
    base = f"/api/v1/robots/{finished_mission['robot_id']}/missions/{finished_mission['id']}"
    csv = svc.get(f"{base}/export.csv")
    mcap = svc.get(f"{base}/export.mcap")
    if csv.status_code == 404 and mcap.status_code == 404:
        pytest.skip(
            "GET .../export.csv and .../export.mcap answer 404: the exports are not in the service yet"
        )
    assert csv.status_code == 200 and "text/csv" in csv.headers["content-type"], csv.text[:200]
    header, *rows = csv.text.splitlines()
    assert header.startswith("t,x,y,theta,") and rows, csv.text[:200]
    assert mcap.status_code == 200 and mcap.content[:8] == b"\x89MCAP0\r\n", mcap.content[:16]
