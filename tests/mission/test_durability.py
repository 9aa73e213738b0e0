"""Durability and bounded resources of the mission service's storage and bus side.

* A child process writing missions and events through the real bridge is SIGKILLed mid-write, five times
  on the same file: ``PRAGMA integrity_check`` is ``ok`` every time and every mission the bridge had
  acknowledged (what ``POST /api/v1/missions`` answers 201 for) is there. A SIGKILL tests the process
  dying, not the machine: what SQLite had written is in the page cache either way. ``synchronous = FULL``
  (checked here) is what makes a commit survive a power cut as well.
* A mission is committed before it is published; event tables are pruned to their bound; the inbox drops
  (and counts) what it cannot hold, streams before events.
"""

from __future__ import annotations

import logging
import random
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

from services.mission.db import PRUNE_EVERY, Database
from services.mission.inbox import BoundedInbox
from services.mission.schemas import MissionCreate
from shared.bus import Received
from shared.keys import Topic
from shared.messages import Mode, Pose, Transition
from tests.mission.stub import stub_bridge

log = logging.getLogger(__name__)
REPO = Path(__file__).resolve().parents[2]
MAX_EVENTS = 300
KILLS = 5


def _read_acks(proc: subprocess.Popen[str], acks: list[str]) -> None:
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.startswith("ack "):
            acks.append(line.split()[1])


def test_sigkill_mid_write_keeps_the_file_whole_and_every_acknowledged_mission(tmp_path) -> None:
    db_path = tmp_path / "mission.sqlite3"
    rng = random.Random(15)
    acked: list[str] = []
    for round_ in range(KILLS):
        acks: list[str] = []
        proc = subprocess.Popen(
            [sys.executable, "-m", "tests.mission.crash_writer", str(db_path), str(MAX_EVENTS)],
            cwd=REPO,
            stdout=subprocess.PIPE,
            text=True,
        )
        reader = threading.Thread(target=_read_acks, args=(proc, acks), daemon=True)
        reader.start()
        try:
            # Wait for the first ack (imports take a while), then kill at a random moment after it.
            deadline = time.monotonic() + 20.0
            while not acks and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.01)
            assert acks, f"round {round_}: the writer acknowledged nothing (exit {proc.poll()})"
            time.sleep(rng.uniform(0.05, 0.6))
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            reader.join(5.0)
        acked.extend(acks)
        conn = sqlite3.connect(db_path)
        try:
            assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok", f"round {round_}"
            stored = {r[0] for r in conn.execute("SELECT id FROM missions")}
            lost = [m for m in acked if m not in stored]
            assert not lost, f"round {round_}: acknowledged missions lost: {lost[:5]}"
            for table in ("transitions", "goal_events"):
                n = conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]
                assert n <= MAX_EVENTS + PRUNE_EVERY - 1, f"{table} holds {n} rows"
        finally:
            conn.close()
    log.info("%d SIGKILLs mid-write: integrity ok, %d acknowledged missions, none lost", KILLS, len(acked))
    # The service opens the file again without complaint.
    Database(db_path).close()


def test_database_commits_with_synchronous_full(tmp_path) -> None:
    db = Database(tmp_path / "m.sqlite3")
    try:
        assert db._query("PRAGMA synchronous")[0][0] == 2, "FULL"
        assert db._query("PRAGMA journal_mode")[0][0] == "wal"
    finally:
        db.close()


def test_mission_is_committed_before_it_is_published(tmp_path) -> None:
    db_path = tmp_path / "m.sqlite3"
    bridge, bus = stub_bridge(db_path)
    seen: list[tuple[Topic, bool]] = []

    def on_put(topic: Topic, msg: object) -> None:
        # Another connection sees only committed rows.
        other = sqlite3.connect(db_path)
        try:
            table, row_id = ("faults", msg.fault_id) if topic == Topic.FAULT else ("missions", msg.mission_id)  # type: ignore[attr-defined]
            rows = other.execute(f"SELECT COUNT(*) FROM {table} WHERE id = ?", (row_id,)).fetchone()[0]
            seen.append((topic, rows == 1))
        finally:
            other.close()

    bus.on_put = on_put
    req = MissionCreate.model_validate(
        {"goals": [{"x": 0.0, "y": 5.0}], "faults": [{"kind": "pose_jump", "magnitude": 0.5}]}
    )
    m = bridge.create_mission(req)
    assert [t for t, _ in seen] == [Topic.MISSION_GOAL, Topic.FAULT], seen
    assert all(committed for _, committed in seen), f"published before the commit: {seen}"
    assert bridge.db.get_mission(m.id) is not None


def test_event_tables_keep_at_most_max_events_rows_oldest_pruned() -> None:
    db = Database(":memory:", max_events=100)
    t = Transition(stamp_s=0.0, from_mode=Mode.RUN, to_mode=Mode.BRAKE, reason="pose_jump")
    last = 0
    for _ in range(1000):
        with db.transaction() as conn:
            last = db.add_transition(conn, "r1", t, "now")
    n = db.count_transitions()
    assert 100 <= n <= 100 + PRUNE_EVERY - 1, n
    ids = [r.id for r in db.list_transitions(limit=1000)]
    assert max(ids) == last and min(ids) > last - n, "the newest rows are the ones kept"


def test_inbox_drops_streams_first_and_counts_every_drop() -> None:
    inbox = BoundedInbox(16)
    pose = Received(Topic.POSE, "r1", Pose(stamp_s=0.0, x_m=0.0, y_m=0.0, theta_rad=0.0))
    event = Received(
        Topic.TRANSITION, "r1", Transition(stamp_s=0.0, from_mode=Mode.RUN, to_mode=Mode.RUN, reason="rho_ok")
    )
    for _ in range(100):
        inbox.push(pose)
    assert len(inbox) == 4, "streams get a quarter of the inbox"
    for _ in range(20):
        inbox.push(event)
    assert len(inbox) == 16, "events still fit after a stream flood"
    counters = inbox.counters()
    assert counters["dropped_pose"] == 96 and counters["dropped_transition"] == 8, counters
    items = inbox.drain(0.0)
    assert items[0] is pose and len(items) == 16, "a drain takes everything, oldest first"
    assert inbox.drain(0.01) == []
