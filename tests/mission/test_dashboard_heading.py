"""The mission editor's parking heading of the safe site (issue 11) in headless Chromium.

The operator types degrees; the page sends ``safe_site.heading_rad`` in radians (the factor of Python's
``math.radians``, so the API receives exactly ``math.radians`` of what was typed), refuses what is not a
number or outside the schema's range before anything is sent, and keeps the heading of a mission it copies.
The real app, bridge and database run in-process over a stub bus (tests/mission/stub.py), served by uvicorn
on 127.0.0.1 in a thread: no router, no robot, a few seconds.
"""

from __future__ import annotations

import math
import socket
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field

import pytest

from tests.mission.conftest import TOKEN, wait_until
from tests.mission.stub import stub_app
from tests.mission.test_dashboard import launch, needs_chromium

SAFE = (1.5, -0.5)
GOALS = [(2.0, 3.0), (-1.0, 5.0)]


@dataclass
class Served:
    base_url: str
    client: object
    posts: list[dict] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)


@pytest.fixture
def served() -> Iterator[Served]:
    """The stub app on a free port of 127.0.0.1, for as long as the test runs."""
    import httpx
    import uvicorn

    app, _bridge, _bus = stub_app()
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        wait_until(lambda: server.started, 10.0, "uvicorn serving the stub app")
        base_url = f"http://127.0.0.1:{port}"
        with httpx.Client(base_url=base_url, timeout=5.0) as client:
            yield Served(base_url, client)
    finally:
        server.should_exit = True
        thread.join(10.0)
        sock.close()


@pytest.fixture
def page(served) -> Iterator[object]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = launch(p)
        try:
            pg = browser.new_page(viewport={"width": 1400, "height": 1000})

            def record(request) -> None:
                if request.method == "POST" and request.url.endswith("/missions"):
                    served.posts.append(request.post_data_json)

            pg.on("pageerror", lambda e: served.errors.append(str(e)))
            pg.on("request", record)
            pg.goto(f"{served.base_url}/#token={TOKEN}", timeout=30_000)
            pg.wait_for_function("window.goalreach !== undefined", timeout=20_000)
            yield pg
        finally:
            browser.close()


def draft_goals_by_clicks(page, goals: list[tuple[float, float]]) -> None:
    """Click the goals on the map (edit mode on), framed first with the page's own Fit."""
    page.evaluate("pts => window.goalreach.map.fit(pts)", [list(g) for g in [*goals, SAFE]])
    page.check("#edit-mode")
    box = page.locator("#map").bounding_box()
    for x, y in goals:
        p = page.evaluate("([x, y]) => window.goalreach.map.toContainer(x, y)", [x, y])
        page.mouse.click(box["x"] + p["x"], box["y"] + p["y"])
    for axis, v in zip(("x", "y"), SAFE, strict=True):
        page.fill(f"#safe-{axis}", str(v))
        page.dispatch_event(f"#safe-{axis}", "change")


def heading_errors(page) -> list[str]:
    errors = page.locator('#draft-problems li[data-level="error"]').all_inner_texts()
    return [t for t in errors if "heading" in t]


def body_heading(page) -> object:
    """The heading_rad the editor would POST now."""
    return page.evaluate("window.goalreach.editor.body().safe_site.heading_rad")


@needs_chromium
def test_the_safe_site_heading_is_typed_in_degrees_and_posted_in_radians(served, page) -> None:
    draft_goals_by_clicks(page, GOALS)
    assert page.locator("#draft-goals tbody tr").count() == 2
    assert page.inner_text("#safe-heading-rad") == "no turn", "empty: the paper's safe site"
    assert "heading_rad" not in page.evaluate("window.goalreach.editor.body().safe_site")
    assert page.get_attribute("#editor", "data-valid") == "true", page.inner_text("#draft-problems")

    # Not a number, out of range: an inline error naming the heading, the button off, and submit() refuses.
    for bad in ("abc", "12..5", "90 deg", "400", "-361", "1e3"):
        page.fill("#safe-heading", bad)
        errors = heading_errors(page)
        assert errors, (bad, page.inner_text("#draft-problems"))
        assert ("not a number" in errors[0]) == (bad in ("abc", "12..5", "90 deg")), (bad, errors)
        assert page.is_disabled("#btn-submit-draft"), bad
        assert page.get_attribute("#safe-heading", "aria-invalid") == "true", bad
        page.evaluate("window.goalreach.editor.submit()")
        assert page.inner_text("#draft-status").startswith("not submitted: safe site heading"), bad
    assert "-360..360" in heading_errors(page)[0], "the range is the schema's, in degrees"
    # The schema's bounds (+-2 pi rad) themselves are valid.
    for edge in ("360", "-360", "45\u00b0"):
        page.fill("#safe-heading", edge)
        assert not heading_errors(page) and not page.is_disabled("#btn-submit-draft"), edge
    assert not served.posts, "nothing was submitted while the heading was wrong"
    assert served.client.get("/api/v1/missions").json()["data"] == []

    page.fill("#safe-heading", "-135.5")
    assert page.inner_text("#safe-heading-rad") == f"= {math.radians(-135.5):.4f} rad"
    arrow = page.locator(".draft-safe .draft-safe-heading")
    assert arrow.is_visible() and "rotate(135.5deg)" in (arrow.get_attribute("style") or ""), (
        "the draft's safe site shows the heading as an arrow (CSS turns clockwise)"
    )
    page.click("#btn-submit-draft")
    page.wait_for_selector('#draft-status[data-kind="ok"]', timeout=10_000)

    assert len(served.posts) == 1
    sent = served.posts[0]["safe_site"]
    assert sent == {"x": SAFE[0], "y": SAFE[1], "heading_rad": math.radians(-135.5)}, sent
    assert all("heading_rad" not in g for g in served.posts[0]["goals"]), "MissionCreate's goals have none"
    m = served.client.get("/api/v1/missions").json()["data"][0]
    assert m["safe_site"]["heading_rad"] == math.radians(-135.5), "exactly the radians of the degrees typed"
    assert [g["heading_rad"] for g in m["goals"]] == [None, None]

    # The live map and the goals table show it.
    page.wait_for_selector("#safe-site-heading", state="attached", timeout=10_000)
    assert float(page.get_attribute("#safe-site-heading", "data-heading")) == math.radians(-135.5)
    page.wait_for_function("document.getElementById('mission-goals').innerText.includes('facing')")
    row = page.locator("#mission-goals tbody tr", has_text="safe site")
    assert "facing -135.5\u00b0" in row.inner_text()

    # Copying the mission back into the editor restores its heading, to the bit.
    page.fill("#safe-heading", "")
    assert page.inner_text("#safe-heading-rad") == "no turn"
    page.wait_for_selector(f'#missions tbody tr[data-id="{m["id"]}"].selected', timeout=10_000)
    page.click("#draft-from-mission")
    assert page.input_value("#safe-heading") == "-135.5"
    body = page.evaluate("window.goalreach.editor.body()")
    assert body["safe_site"] == sent, "a re-submitted copy sends the same heading"
    assert [(g["x"], g["y"]) for g in body["goals"]] == [(g["x"], g["y"]) for g in m["goals"]]
    assert not served.errors, f"page errors: {served.errors}"


@needs_chromium
def test_a_copied_heading_survives_the_degree_rounding_of_its_field(served, page) -> None:
    # A heading from the API (or the CLI's --safe-heading) with more digits than the field shows.
    rad = 1.2345678901234567
    body = {"goals": [{"x": 2.0, "y": 3.0}], "safe_site": {"x": 0.0, "y": 0.0, "heading_rad": rad}}
    r = served.client.post("/api/v1/missions", json=body, headers={"Authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 201, r.text
    page.wait_for_selector(f'#missions tbody tr[data-id="{r.json()["id"]}"]', timeout=10_000)
    page.click(f'#missions tbody tr[data-id="{r.json()["id"]}"]')
    page.click("#draft-from-mission")
    shown = page.input_value("#safe-heading")
    assert shown == f"{round(math.degrees(rad), 4):g}", shown
    assert body_heading(page) == rad, "kept to the bit"
    page.fill("#safe-heading", "71")
    page.fill("#safe-heading", shown)
    assert body_heading(page) == rad, "typed back: the same"
    page.fill("#safe-heading", "71")
    assert body_heading(page) == math.radians(71)
    assert not served.errors, f"page errors: {served.errors}"
