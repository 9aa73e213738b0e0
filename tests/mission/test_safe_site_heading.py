"""The safe site's parking heading (issue 11) through the API, the database and the bus: stored, returned,
published to the supervisor; missing means the paper's safe site; a version-4 database is upgraded."""

from __future__ import annotations

import dataclasses
import sqlite3

from starlette.testclient import TestClient

from services.mission.db import MIGRATIONS, Database
from shared.keys import Topic
from shared.messages import MissionGoal
from tests.mission.conftest import AUTH
from tests.mission.stub import stub_app


def test_a_safe_site_heading_is_stored_published_and_returned() -> None:
    app, bridge, bus = stub_app()
    client = TestClient(app)
    body = {"goals": [{"x": 2.0, "y": 0.0}], "safe_site": {"x": 0.5, "y": -0.5, "heading_rad": 1.25}}
    r = client.post("/api/v1/missions", json=body, headers=AUTH)
    assert r.status_code == 201, r.text
    assert r.json()["safe_site"]["heading_rad"] == 1.25
    got = client.get(f"/api/v1/missions/{r.json()['id']}", headers=AUTH).json()
    assert got["safe_site"]["heading_rad"] == 1.25 and got["goals"][0]["heading_rad"] is None
    sent = [m for t, m in bus.sent if t == Topic.MISSION_GOAL]
    assert isinstance(sent[-1], MissionGoal) and sent[-1].safe_site.heading_rad == 1.25
    assert (sent[-1].safe_site.x, sent[-1].safe_site.y) == (0.5, -0.5)
    stored = bridge.db.get_mission(r.json()["id"])
    assert stored is not None and stored.safe_site.heading_rad == 1.25


def test_a_safe_site_without_a_heading_is_the_papers() -> None:
    app, _bridge, bus = stub_app()
    client = TestClient(app)
    for body in (
        {"goals": [{"x": 2.0, "y": 0.0}]},
        {"goals": [{"x": 2.0, "y": 0.0}], "safe_site": {"x": 1, "y": 1}},
    ):
        r = client.post("/api/v1/missions", json=body, headers=AUTH)
        assert r.status_code == 201, r.text
        assert r.json()["safe_site"]["heading_rad"] is None
        client.post(f"/api/v1/missions/{r.json()['id']}/cancel", headers=AUTH)
    sent = [m for t, m in bus.sent if t == Topic.MISSION_GOAL]
    assert sent and all(m.safe_site.heading_rad is None for m in sent)


def test_a_safe_site_heading_out_of_range_is_refused_and_nothing_is_stored() -> None:
    app, bridge, bus = stub_app()
    client = TestClient(app)
    for heading in (7.0, -100.0, "north"):
        body = {"goals": [{"x": 2.0, "y": 0.0}], "safe_site": {"x": 0.0, "y": 0.0, "heading_rad": heading}}
        r = client.post("/api/v1/missions", json=body, headers=AUTH)
        assert r.status_code == 422, (heading, r.text)
        assert "heading_rad" in r.text
    assert bridge.db.list_missions()[1] == 0 and bus.sent == []


def test_a_version_4_database_keeps_its_missions_and_gains_the_heading(tmp_path) -> None:
    path = tmp_path / "v4.sqlite3"
    conn = sqlite3.connect(path)
    for script in MIGRATIONS[:4]:
        conn.executescript(script)
    conn.execute("CREATE TABLE schema_version (version INTEGER NOT NULL)")
    conn.execute("INSERT INTO schema_version (version) VALUES (4)")
    conn.execute(
        "INSERT INTO missions (id, robot_id, state, goal_tol_m, on_failure, created_at) "
        "VALUES ('m-v4', 'r1', 'completed', 0.1, 'safe_return', '2026-01-01T00:00:00+00:00')"
    )
    for idx, x in ((0, 2.0), (-1, 0.0)):
        conn.execute(
            "INSERT INTO goals (mission_id, idx, x, y, state) VALUES ('m-v4', ?, ?, 0.0, 'reached')", (idx, x)
        )
    conn.commit()
    conn.close()
    db = Database(path)
    assert db.schema_version() == len(MIGRATIONS) == 5
    old = db.get_mission("m-v4")
    assert old is not None and old.safe_site.heading_rad is None, "an old safe site has no heading"
    new = dataclasses.replace(old, id="m-v5", safe_site=dataclasses.replace(old.safe_site, heading_rad=-0.5))
    db.save_mission(new)
    again = db.get_mission("m-v5")
    assert again is not None and again.safe_site.heading_rad == -0.5
    assert again.to_mission_goal(0.0).safe_site.heading_rad == -0.5
    db.close()
