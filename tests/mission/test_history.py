"""Mission history (issue 16): samples at 10 Hz of robot time while a mission is live, the history API,
the CSV and MCAP exports, retention and the migration, on the real bridge, database and app (stub bus)."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import sqlite3

import pytest
from mcap.reader import make_reader
from starlette.testclient import TestClient

from services.mission.bridge import HISTORY_BATCH, HISTORY_PERIOD_S
from services.mission.db import MIGRATIONS, Database, SampleRow, evenly_spaced
from services.mission.export import CSV_HEADER
from shared.bus import Received
from shared.keys import Topic
from shared.messages import (
    Command,
    Mode,
    Pose,
    Reference,
    SupervisorState,
    Telemetry,
    Transition,
)
from tests.mission.conftest import AUTH
from tests.mission.stub import stub_app

FRAME_S = 0.05


def feed(bridge, topic: Topic, msg) -> None:
    bridge.handle(Received(topic, "r1", msg))


def drive(bridge, mission_id: str, frames: int, start: int = 0, telemetry_from: int = 0) -> None:
    """``frames`` camera frames of streams in the bus's order: pose, reference, command, state, telemetry."""
    for k in range(start, start + frames):
        t = round(k * FRAME_S, 6)
        x = 0.01 * k
        feed(bridge, Topic.POSE, Pose(stamp_s=t, x_m=x, y_m=0.5 * x, theta_rad=0.001 * k))
        feed(bridge, Topic.REFERENCE, Reference(stamp_s=t, v_mps=0.2, omega_radps=0.01 * (k % 7)))
        feed(bridge, Topic.COMMAND, Command(stamp_s=t, v_mps=0.19, omega_radps=0.01, E_m=1.0, O_m=2.5))
        mode = Mode.WARNING if k % 20 == 0 else Mode.RUN
        state = SupervisorState(
            stamp_s=t, mode=mode, reason="rho_ok", rho=0.4, E_m=1.0, O_m=2.5, mission_id=mission_id
        )
        feed(bridge, Topic.SUPERVISOR, state)
        if k >= telemetry_from:
            feed(
                bridge,
                Topic.TELEMETRY,
                Telemetry(
                    stamp_s=t,
                    v_ref_mps=0.19,
                    omega_ref_radps=0.01,
                    v_meas_mps=0.18 + 0.0001 * k,
                    omega_meas_radps=0.009,
                    wheel_speed_mps=[0.17, 0.19, 0.17, 0.19],
                    u=[0.3, 0.31, 0.32, 0.33],
                    chi_hat=[0.0] * 4,
                ),
            )


@pytest.fixture
def running():
    """The in-process app with one running mission."""
    app, bridge, bus = stub_app()
    client = TestClient(app)
    r = client.post("/api/v1/missions", json={"goals": [{"x": 3.0, "y": 1.5}]}, headers=AUTH)
    assert r.status_code == 201, r.text
    mid = r.json()["id"]
    loaded = Transition(stamp_s=0.0, from_mode="RUN", to_mode="RUN", reason="mission_loaded", mission_id=mid)
    feed(bridge, Topic.TRANSITION, loaded)
    assert bridge.mission(mid).state == "running"
    yield client, bridge, mid
    client.close()


def test_history_is_sampled_at_10_hz_of_robot_time_while_the_mission_is_live(running) -> None:
    client, bridge, mid = running
    drive(bridge, mid, 200, telemetry_from=50)  # 10 robot s
    h = client.get(f"/api/v1/missions/{mid}/history").json()
    assert h["mission_id"] == mid and h["period_s"] == HISTORY_PERIOD_S
    ts = [s["t"] for s in h["samples"]]
    assert len(ts) == h["samples_stored"] == 100, "one sample per 0.1 robot s"
    assert ts == pytest.approx([0.1 * i for i in range(100)])
    first, second, last = h["samples"][0], h["samples"][1], h["samples"][-1]
    # No supervisor state yet: the first pose takes the first sample, alone.
    assert (first["x"], first["v_ref"], first["mode"]) == (0.0, None, None)
    # Then the frame's supervisor state does: pose, reference, command and state of one frame.
    assert (second["x"], second["y"], second["v_ref"], second["v_cmd"]) == (0.02, 0.01, 0.2, 0.19)
    assert second["omega_ref"] == 0.02 and second["mode"] == "RUN" and h["samples"][10]["mode"] == "WARNING"
    assert second["v_meas"] is None and second["wheel_speed_mps"] is None and second["u"] is None, "not yet"
    assert last["wheel_speed_mps"] == [0.17, 0.19, 0.17, 0.19] and last["u"] == [0.3, 0.31, 0.32, 0.33]
    assert last["t"] == pytest.approx(9.9) and last["x"] == pytest.approx(1.98) and last["rho"] == 0.4
    assert (last["E"], last["O"]) == (1.0, 2.5)
    assert [t["reason"] for t in h["transitions"]] == ["mission_loaded"]
    assert h["goals"] == client.get(f"/api/v1/missions/{mid}").json()["goals"]


def test_history_grows_only_while_live_and_is_kept_after_the_end(running) -> None:
    client, bridge, mid = running
    drive(bridge, mid, 40)
    n = client.get(f"/api/v1/missions/{mid}/history").json()["samples_stored"]
    assert n == 20
    done = Transition(stamp_s=2.0, from_mode="RUN", to_mode="RUN", reason="mission_complete", mission_id=mid)
    feed(bridge, Topic.TRANSITION, done)
    assert bridge.mission(mid).state == "completed"
    drive(bridge, mid, 40, start=40)
    h = client.get(f"/api/v1/missions/{mid}/history").json()
    assert h["samples_stored"] == n, "nothing is sampled once the mission has ended"
    assert [t["reason"] for t in h["transitions"]] == ["mission_loaded", "mission_complete"]


def test_the_brake_after_a_completed_mission_is_sampled_until_the_robot_rests(running) -> None:
    """A fault on arrival at the last goal (the paper's tables 7 and 8): the mission completes, then the
    supervisor brakes and returns to the safe site under the same mission id; the history keeps that."""
    client, bridge, mid = running
    drive(bridge, mid, 40)
    done = Transition(stamp_s=2.0, from_mode="RUN", to_mode="RUN", reason="mission_complete", mission_id=mid)
    feed(bridge, Topic.TRANSITION, done)
    n = client.get(f"/api/v1/missions/{mid}/history").json()["samples_stored"]
    phases = [(Mode.BRAKE, "pose_jump", 20), (Mode.SAFE_RETURN, "braked_to_rest", 40)]
    phases.append((Mode.SAFE_RETURN, "safe_site_reached", 40))
    k = 40
    for mode, reason, frames in phases:
        for _ in range(frames):
            t = round(k * FRAME_S, 6)
            feed(bridge, Topic.POSE, Pose(stamp_s=t, x_m=0.01 * k, y_m=0.0, theta_rad=0.0))
            state = SupervisorState(
                stamp_s=t, mode=mode, reason=reason, rho=0.2, E_m=0.5, O_m=2.5, mission_id=mid, latched=True
            )
            feed(bridge, Topic.SUPERVISOR, state)
            k += 1
    h = client.get(f"/api/v1/missions/{mid}/history").json()
    modes = [x["mode"] for x in h["samples"][n:]]
    assert modes.count("BRAKE") == 10 and modes.count("SAFE_RETURN") == 21, modes
    assert h["samples_stored"] == n + 31, "the return, then one sample at rest, then none while it waits"
    assert bridge.mission(mid).state == "completed", "the record itself does not change"


def test_samples_are_committed_in_batches_and_before_every_read(running) -> None:
    client, bridge, mid = running
    drive(bridge, mid, 2 * (HISTORY_BATCH - 1))  # one batch short
    assert bridge.db.count_samples(mid) == 0, "no commit per sample"
    drive(bridge, mid, 2, start=2 * (HISTORY_BATCH - 1))
    assert bridge.db.count_samples(mid) == HISTORY_BATCH
    drive(bridge, mid, 6, start=2 * HISTORY_BATCH)
    assert client.get(f"/api/v1/missions/{mid}/history").json()["samples_stored"] == HISTORY_BATCH + 3


def test_a_stale_or_lost_stream_is_null_and_robot_time_starting_over_samples_again(running) -> None:
    client, bridge, mid = running
    drive(bridge, mid, 20)
    # The localization goes quiet for 2 robot s while the rest goes on: its last pose is not known there.
    for k in range(20, 60):
        t = round(k * FRAME_S, 6)
        state = SupervisorState(
            stamp_s=t, mode="BRAKE", reason="pose_lost", rho=0.0, E_m=0.0, O_m=1.0, mission_id=mid
        )
        feed(bridge, Topic.SUPERVISOR, state)
    feed(bridge, Topic.POSE, Pose(stamp_s=3.0, x_m=1.0, y_m=1.0, theta_rad=0.0, valid=False, tracking="LOST"))
    feed(
        bridge,
        Topic.SUPERVISOR,
        SupervisorState(
            stamp_s=3.0, mode="BRAKE", reason="pose_lost", rho=0.0, E_m=0.0, O_m=1.0, mission_id=mid
        ),
    )
    samples = client.get(f"/api/v1/missions/{mid}/history").json()["samples"]
    by_t = {round(s["t"], 2): s for s in samples}
    assert by_t[1.2]["x"] is not None and by_t[1.2]["v_ref"] is not None, "within 0.5 s of the last pose"
    assert by_t[2.5]["x"] is None and by_t[2.5]["v_ref"] is None and by_t[2.5]["mode"] == "BRAKE"
    assert by_t[3.0]["x"] is None, "an invalid pose is no pose"
    # The robot restarted: its time starts over, and so does the sampling (in arrival order).
    drive(bridge, mid, 4)
    samples = client.get(f"/api/v1/missions/{mid}/history").json()["samples"]
    assert [s["t"] for s in samples[-2:]] == [0.0, 0.1]


def test_downsampling_bounds_the_count_and_spreads_evenly(running) -> None:
    client, bridge, mid = running
    drive(bridge, mid, 400)  # 200 samples
    for n in (1, 2, 7, 50, 199, 200, 5000):
        samples = client.get(f"/api/v1/missions/{mid}/history", params={"max_samples": n}).json()["samples"]
        assert len(samples) == min(n, 200), f"max_samples={n}: {len(samples)} samples"
        if n >= 2:
            assert samples[0]["t"] == 0.0 and samples[-1]["t"] == pytest.approx(19.9), f"ends kept at {n}"
        gaps = [b["t"] - a["t"] for a, b in zip(samples, samples[1:], strict=False)]
        if gaps:
            assert max(gaps) - min(gaps) <= HISTORY_PERIOD_S + 1e-9, f"max_samples={n}: uneven {gaps}"
    for bad in (0, -1, 200_001, "x"):
        r = client.get(f"/api/v1/missions/{mid}/history", params={"max_samples": bad})
        assert r.status_code == 422, (bad, r.text)


def test_evenly_spaced_indices_are_exactly_k_distinct_ones_with_both_ends() -> None:
    for n in range(0, 60):
        for k in range(1, 70):
            got = evenly_spaced(n, k)
            assert got == sorted(set(got)) and len(got) == min(n, k), (n, k, got)
            if n and k >= 2:
                assert got[0] == 0 and got[-1] == n - 1, (n, k, got)


def test_the_csv_export_has_a_header_and_one_row_per_sample(running) -> None:
    client, bridge, mid = running
    drive(bridge, mid, 100, telemetry_from=20)
    r = client.get(f"/api/v1/missions/{mid}/export.csv")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert r.headers["content-disposition"] == f'attachment; filename="{mid}-history.csv"'
    rows = list(csv.DictReader(io.StringIO(r.text)))
    history = client.get(f"/api/v1/missions/{mid}/history").json()["samples"]
    assert len(rows) == len(history) == 50 and tuple(rows[0]) == CSV_HEADER
    for row, s in zip(rows, history, strict=True):
        assert float(row["t"]) == s["t"] and float(row["x"]) == s["x"] and row["mode"] == (s["mode"] or "")
        wheels = [row[f"wheel_speed_mps_{i}"] for i in range(4)]
        if s["wheel_speed_mps"] is None:
            assert wheels == ["", "", "", ""] and row["v_meas"] == "", "unknown is an empty cell"
        else:
            assert [float(w) for w in wheels] == s["wheel_speed_mps"]
            assert [float(row[f"u_{i}"]) for i in range(4)] == s["u"]
            assert float(row["v_meas"]) == s["v_meas"], "floats survive the CSV exactly"


def test_the_mcap_export_reads_back_with_schemas_and_every_message(running) -> None:
    client, bridge, mid = running
    drive(bridge, mid, 100, telemetry_from=20)
    feed(
        bridge,
        Topic.TRANSITION,
        Transition(stamp_s=4.0, from_mode="RUN", to_mode="WARNING", reason="rho_warn", mission_id=mid),
    )
    r = client.get(f"/api/v1/missions/{mid}/export.mcap")
    assert r.status_code == 200
    assert r.headers["content-disposition"] == f'attachment; filename="{mid}-history.mcap"'
    history = client.get(f"/api/v1/missions/{mid}/history").json()
    samples = history["samples"]
    reader = make_reader(io.BytesIO(r.content))
    summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    topics = {ch.topic: ch for ch in summary.channels.values()}
    assert set(topics) == {"/pose", "/reference", "/command", "/measured", "/supervisor", "/transitions"}
    schemas = {s.id: s for s in summary.schemas.values()}
    for ch in topics.values():
        schema = schemas[ch.schema_id]
        assert ch.message_encoding == "json" and schema.encoding == "jsonschema"
        assert json.loads(schema.data)["type"] == "object", f"{schema.name} is a JSON schema"
    assert schemas[topics["/pose"].schema_id].name == "goalreach.HistoryPose"
    counts = {
        ch.topic: summary.statistics.channel_message_counts.get(cid, 0)
        for cid, ch in summary.channels.items()
    }
    known = {
        "/pose": sum(s["x"] is not None for s in samples),
        "/reference": sum(s["v_ref"] is not None for s in samples),
        "/command": sum(s["v_cmd"] is not None for s in samples),
        "/measured": sum(s["v_meas"] is not None for s in samples),
        "/supervisor": sum(s["mode"] is not None for s in samples),
        "/transitions": len(history["transitions"]),
    }
    # Telemetry from 1.0 s on: the sample at 1.0 s is taken on that frame's state, before its telemetry.
    assert counts == known and counts["/measured"] == 39 and counts["/pose"] == 50
    by_topic: dict[str, list] = {t: [] for t in topics}
    for _schema, channel, message in reader.iter_messages(log_time_order=False):
        by_topic[channel.topic].append((message.log_time, json.loads(message.data)))
    s = samples[37]
    at = {topic: {m.get("t"): (ns, m) for ns, m in msgs} for topic, msgs in by_topic.items()}
    log_ns, measured = at["/measured"][s["t"]]
    assert log_ns == round(s["t"] * 1e9), "log time is robot time"
    wheels = {"wheel_speed_mps": s["wheel_speed_mps"], "u": s["u"]}
    assert measured == {"t": s["t"], "v": s["v_meas"], "omega": s["omega_meas"], **wheels}
    assert at["/pose"][s["t"]][1] == {"t": s["t"], "x": s["x"], "y": s["y"], "theta": s["theta"]}
    assert at["/command"][s["t"]][1] == {"t": s["t"], "v": s["v_cmd"], "omega": s["omega_cmd"]}
    supervisor = {"t": s["t"], "mode": s["mode"], "rho": s["rho"], "E": s["E"], "O": s["O"]}
    supervisor |= {"circle_x": s["circle_x"], "circle_y": s["circle_y"]}
    assert at["/supervisor"][s["t"]][1] == supervisor and s["circle_x"] is not None
    last_transition = by_topic["/transitions"][-1][1]
    assert last_transition == history["transitions"][-1] and last_transition["reason"] == "rho_warn"
    meta = list(reader.iter_metadata())
    assert meta and meta[0].name == "goalreach.mission" and meta[0].metadata["mission_id"] == mid


def test_unknown_missions_and_other_robots_missions_are_404(running) -> None:
    client, bridge, mid = running
    for path in ("history", "export.csv", "export.mcap"):
        r = client.get(f"/api/v1/missions/m-nope/{path}")
        assert r.status_code == 404 and r.json()["detail"] == "mission_not_found", (path, r.text)
        r = client.get(f"/api/v1/robots/r9/missions/{mid}/{path}")
        assert r.status_code == 404 and r.json()["detail"] == "robot_not_served", (path, r.text)
        assert client.get(f"/api/v1/robots/r1/missions/{mid}/{path}").status_code == 200, path


def test_retention_keeps_the_newest_samples_over_all_missions(tmp_path) -> None:
    db = Database(tmp_path / "m.sqlite3", max_samples=1000)
    for batch in range(30):
        db.add_samples([SampleRow(f"m{batch // 10}", 0.1 * (100 * batch + i), x=1.0) for i in range(100)])
    assert db.count_samples("m0") == 0 and db.count_samples("m1") == 0, "the oldest mission goes first"
    assert db.count_samples("m2") == 1000
    rows = db.list_samples("m2")
    assert rows[0].robot_s == pytest.approx(200.0) and rows[-1].robot_s == pytest.approx(299.9)
    db.close()


def test_a_version_2_database_gains_the_history_table(tmp_path) -> None:
    path = tmp_path / "old.sqlite3"
    conn = sqlite3.connect(path)
    for script in MIGRATIONS[:2]:
        conn.executescript(script)
    conn.execute("CREATE TABLE schema_version (version INTEGER NOT NULL)")
    conn.execute("INSERT INTO schema_version (version) VALUES (2)")
    conn.commit()
    conn.close()
    db = Database(path)
    assert db.schema_version() == len(MIGRATIONS) == 5
    row = SampleRow(
        "m-old", 1.5, x=1.0, wheel_speed_mps=(1.0, 2.0, 3.0, 4.0), u=(0.1, 0.2, 0.3, 0.4), mode="RUN"
    )
    db.add_samples([row])
    assert db.list_samples("m-old") == [row], "a sample round-trips, unknown fields as None"
    db.close()


def test_samples_with_nan_never_reach_the_database() -> None:
    # The bus refuses non-finite numbers (shared.messages), so a sample holds finite values or None only.
    with pytest.raises(ValueError):
        Pose(stamp_s=0.0, x_m=math.nan, y_m=0.0, theta_rad=0.0)


def test_a_version_3_database_keeps_its_missions_and_gains_goal_tolerances(tmp_path) -> None:
    path = tmp_path / "v3.sqlite3"
    conn = sqlite3.connect(path)
    for script in MIGRATIONS[:3]:
        conn.executescript(script)
    conn.execute("CREATE TABLE schema_version (version INTEGER NOT NULL)")
    conn.execute("INSERT INTO schema_version (version) VALUES (3)")
    conn.execute(
        "INSERT INTO missions (id, robot_id, state, goal_tol_m, on_failure, created_at) "
        "VALUES ('m-v3', 'r1', 'completed', 0.1, 'safe_return', '2026-01-01T00:00:00+00:00')"
    )
    for idx, x in ((0, 2.0), (-1, 0.0)):
        conn.execute(
            "INSERT INTO goals (mission_id, idx, x, y, state) VALUES ('m-v3', ?, ?, 0.0, 'reached')", (idx, x)
        )
    conn.commit()
    conn.close()
    db = Database(path)
    assert db.schema_version() == len(MIGRATIONS)
    old = db.get_mission("m-v3")
    assert old is not None and old.goals[0].goal_tol_m is None, "an old goal keeps the mission's tolerance"
    new = dataclasses.replace(old, id="m-v4", goals=[dataclasses.replace(old.goals[0], goal_tol_m=0.3)])
    db.save_mission(new)
    assert db.get_mission("m-v4").goals[0].goal_tol_m == 0.3  # type: ignore[union-attr]
    db.close()
