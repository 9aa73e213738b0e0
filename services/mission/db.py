"""SQLite persistence of the mission service: missions, goals and results, faults, transitions, events.

One connection shared by the service's threads behind a lock; every write is one transaction, so a
request is stored whole or not at all.

Durability: WAL with ``synchronous = FULL``, so every commit is on disk (fsync of the WAL) when
:meth:`Database.transaction` returns: a mission the API answered 201 for survives a power cut, not only a
killed process. (With NORMAL, WAL commits are durable only at the next checkpoint: a power cut can lose the
last ones.) The price is one fsync per commit, and commits are rare: one per mission, control request,
fault, transition, goal event and mission state change, none per pose.

Retention: the event tables (transitions, goal events, fault events) are filled from the bus, so each keeps
at most ``max_events`` rows (``GOALREACH_DB_MAX_EVENTS``) plus :data:`PRUNE_EVERY` - 1 between prunes: every
:data:`PRUNE_EVERY` inserts, the oldest beyond ``max_events`` are deleted. Missions, their goals and faults
are kept: only authenticated requests create them, one mission at a time.

Mission history (issue 16): ``samples`` holds what the robot did while a mission was live, 10 per robot
second (:class:`SampleRow`: pose, reference, command, measured speeds, wheels, supervisor). The bridge
writes them in batches (one commit per :data:`services.mission.bridge.HISTORY_BATCH` samples or wall
second, not one fsync per sample). The table keeps the newest ``max_samples`` rows over all missions
(``GOALREACH_DB_MAX_SAMPLES``, 1000000: about 28 hours of driving, some 250 MB): each batch deletes the
oldest beyond that, so a long mission loses its beginning first and an old mission's history goes before
a new one's.

The schema is versioned: :data:`MIGRATIONS` lists the scripts in order and :meth:`Database.migrate`
applies the ones a file has not seen yet, so an old database file is upgraded in place and a restart loses
nothing.
"""

from __future__ import annotations

import json
import sqlite3
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, cast

from services.mission.core import (
    SAFE_SITE_INDEX,
    TERMINAL,
    GoalRecord,
    GoalState,
    MissionRecord,
    MissionState,
)
from shared.messages import FailurePolicy, PlannerChoice

PRUNE_EVERY = 256
EVENT_TABLES = ("transitions", "goal_events", "fault_events")

MIGRATIONS: tuple[str, ...] = (
    """
    CREATE TABLE missions (
        id TEXT PRIMARY KEY,
        robot_id TEXT NOT NULL,
        name TEXT NOT NULL DEFAULT '',
        state TEXT NOT NULL,
        reason TEXT NOT NULL DEFAULT '',
        detail TEXT NOT NULL DEFAULT '',
        goal_tol_m REAL NOT NULL,
        on_failure TEXT NOT NULL,
        created_at TEXT NOT NULL,
        created_s REAL,
        started_s REAL,
        ended_s REAL,
        publish_count INTEGER NOT NULL DEFAULT 1
    );
    CREATE INDEX missions_robot_state ON missions (robot_id, state);
    CREATE TABLE goals (
        mission_id TEXT NOT NULL REFERENCES missions (id) ON DELETE CASCADE,
        idx INTEGER NOT NULL,
        x REAL NOT NULL,
        y REAL NOT NULL,
        on_failure TEXT,
        state TEXT NOT NULL,
        final_x REAL,
        final_y REAL,
        error_m REAL,
        started_s REAL,
        ended_s REAL,
        PRIMARY KEY (mission_id, idx)
    );
    CREATE TABLE transitions (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        robot_id TEXT NOT NULL,
        stamp_s REAL NOT NULL,
        from_mode TEXT NOT NULL,
        to_mode TEXT NOT NULL,
        reason TEXT NOT NULL,
        detail TEXT NOT NULL,
        mission_id TEXT NOT NULL,
        goal_index INTEGER NOT NULL,
        received_at TEXT NOT NULL
    );
    CREATE INDEX transitions_mission ON transitions (mission_id);
    CREATE TABLE goal_events (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        robot_id TEXT NOT NULL,
        mission_id TEXT NOT NULL,
        goal_index INTEGER NOT NULL,
        is_safe_site INTEGER NOT NULL,
        status TEXT NOT NULL,
        final_x REAL NOT NULL,
        final_y REAL NOT NULL,
        error_m REAL NOT NULL,
        stamp_s REAL NOT NULL,
        received_at TEXT NOT NULL
    );
    CREATE TABLE faults (
        id TEXT PRIMARY KEY,
        robot_id TEXT NOT NULL,
        mission_id TEXT,
        kind TEXT NOT NULL,
        wheel INTEGER,
        magnitude REAL,
        duration_s REAL,
        trigger TEXT NOT NULL,
        bus_trigger TEXT NOT NULL,
        created_at TEXT NOT NULL,
        created_s REAL,
        transition_mark INTEGER NOT NULL
    );
    CREATE INDEX faults_mission ON faults (mission_id);
    CREATE TABLE fault_events (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        fault_id TEXT NOT NULL,
        service TEXT NOT NULL,
        action TEXT NOT NULL,
        stamp_s REAL NOT NULL,
        received_at TEXT NOT NULL
    );
    CREATE INDEX fault_events_fault ON fault_events (fault_id);
    """,
    # 2: the planner a mission names (issue 12); NULL: the planner service's default.
    """
    ALTER TABLE missions ADD COLUMN planner TEXT;
    """,
    # 3: the mission history (issue 16), 10 samples per robot second while a mission is live. NULL: not
    # known at that sample (no such message yet, or its last one older than the bridge's staleness limit).
    """
    CREATE TABLE samples (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        mission_id TEXT NOT NULL,
        robot_s REAL NOT NULL,
        x REAL,
        y REAL,
        theta REAL,
        v_ref REAL,
        omega_ref REAL,
        v_cmd REAL,
        omega_cmd REAL,
        v_meas REAL,
        omega_meas REAL,
        wheel_speed_0 REAL,
        wheel_speed_1 REAL,
        wheel_speed_2 REAL,
        wheel_speed_3 REAL,
        u_0 REAL,
        u_1 REAL,
        u_2 REAL,
        u_3 REAL,
        mode TEXT,
        rho REAL,
        E REAL,
        O REAL
    );
    CREATE INDEX samples_mission ON samples (mission_id);
    """,
    # 4: a goal's own tolerance (NULL: the mission's), and the safety-circle centre in the history.
    """
    ALTER TABLE goals ADD COLUMN goal_tol_m REAL;
    ALTER TABLE samples ADD COLUMN circle_x REAL;
    ALTER TABLE samples ADD COLUMN circle_y REAL;
    """,
    # 5: the safe site's parking heading (issue 11), on its goal row (idx -1); NULL: no turn, and always
    # NULL on the goals.
    """
    ALTER TABLE goals ADD COLUMN heading_rad REAL;
    """,
)
# The columns of a sample after its mission, in order (SampleRow's fields, the wheels flattened).
SAMPLE_COLUMNS = (
    "robot_s",
    "x",
    "y",
    "theta",
    "v_ref",
    "omega_ref",
    "v_cmd",
    "omega_cmd",
    "v_meas",
    "omega_meas",
    "wheel_speed_0",
    "wheel_speed_1",
    "wheel_speed_2",
    "wheel_speed_3",
    "u_0",
    "u_1",
    "u_2",
    "u_3",
    "mode",
    "rho",
    "E",
    "O",
    "circle_x",
    "circle_y",
)
SAMPLE_PAGE = 5000  # rows per query when a whole history is read (exports)


class DatabaseError(RuntimeError):
    """The database file cannot be opened or has a schema newer than this code."""


@dataclass(frozen=True)
class TransitionRow:
    id: int
    robot_id: str
    stamp_s: float
    from_mode: str
    to_mode: str
    reason: str
    detail: str
    mission_id: str
    goal_index: int
    received_at: str


FaultAction = Literal["armed", "applied", "cleared"]
Four = tuple[float, float, float, float]


@dataclass(frozen=True)
class SampleRow:
    """One sample of a mission's history at robot time ``robot_s``; None: not known then."""

    mission_id: str
    robot_s: float
    x: float | None = None
    y: float | None = None
    theta: float | None = None
    v_ref: float | None = None
    omega_ref: float | None = None
    v_cmd: float | None = None
    omega_cmd: float | None = None
    v_meas: float | None = None
    omega_meas: float | None = None
    wheel_speed_mps: Four | None = None
    u: Four | None = None
    mode: str | None = None
    rho: float | None = None
    E: float | None = None
    O: float | None = None
    circle_x: float | None = None  # the current segment's safety-circle centre (None: no mission segment)
    circle_y: float | None = None

    def values(self) -> tuple[Any, ...]:
        """The row's values in :data:`SAMPLE_COLUMNS` order."""
        wheels = self.wheel_speed_mps or (None, None, None, None)
        u = self.u or (None, None, None, None)
        return (
            self.robot_s,
            self.x,
            self.y,
            self.theta,
            self.v_ref,
            self.omega_ref,
            self.v_cmd,
            self.omega_cmd,
            self.v_meas,
            self.omega_meas,
            *wheels,
            *u,
            self.mode,
            self.rho,
            self.E,
            self.O,
            self.circle_x,
            self.circle_y,
        )


@dataclass(frozen=True)
class FaultEventRow:
    service: str
    action: FaultAction
    stamp_s: float
    received_at: str


@dataclass(frozen=True)
class FaultRow:
    id: str
    robot_id: str
    mission_id: str | None
    kind: str
    wheel: int | None
    magnitude: float | None
    duration_s: float | None
    trigger: dict[str, Any]
    bus_trigger: dict[str, Any]
    created_at: str
    created_s: float | None
    transition_mark: int
    events: tuple[FaultEventRow, ...] = ()


class Database:
    """The mission service's SQLite file (``:memory:`` for a throwaway one)."""

    def __init__(self, path: Path | str, max_events: int = 100_000, max_samples: int = 1_000_000) -> None:
        self.max_events = max_events
        self.max_samples = max_samples
        path_str = str(path)
        if path_str != ":memory:":
            Path(path_str).parent.mkdir(parents=True, exist_ok=True)
        try:
            # Autocommit mode: transactions are opened explicitly by :meth:`transaction`.
            self._conn = sqlite3.connect(path_str, check_same_thread=False, isolation_level=None)
        except sqlite3.Error as exc:
            raise DatabaseError(f"cannot open the database {path_str}: {exc}") from exc
        self._conn.row_factory = sqlite3.Row
        self._lock = threading.RLock()
        self._conn.execute("PRAGMA foreign_keys = ON")
        if path_str != ":memory:":
            # WAL: readers never wait for the writer, and a killed process leaves a consistent file.
            # FULL: a commit is on disk before it returns (module docstring, "Durability").
            self._conn.execute("PRAGMA journal_mode = WAL")
            self._conn.execute("PRAGMA synchronous = FULL")
        self.migrate()

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """One atomic unit of work: committed on success, rolled back on any exception."""
        with self._lock:
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                yield self._conn
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
            self._conn.execute("COMMIT")

    def _pruned(self, conn: sqlite3.Connection, table: str, row_id: int) -> int:
        """Keep ``table`` within ``max_events`` rows (module docstring, "Retention"); returns ``row_id``."""
        if table not in EVENT_TABLES:
            raise ValueError(f"{table} is not an event table")
        if row_id % PRUNE_EVERY == 0 and row_id > self.max_events:
            # Ids only grow (AUTOINCREMENT), so the newest max_events rows are the ids above this one.
            conn.execute(f"DELETE FROM {table} WHERE id <= ?", (row_id - self.max_events,))
        return row_id

    def _query(self, sql: str, params: Sequence[Any] = ()) -> list[sqlite3.Row]:
        with self._lock:
            return list(self._conn.execute(sql, params).fetchall())

    # -- schema ------------------------------------------------------------------------------------

    def schema_version(self) -> int:
        with self._lock:
            self._conn.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL)")
            row = self._conn.execute("SELECT MAX(version) FROM schema_version").fetchone()
            return int(row[0]) if row and row[0] is not None else 0

    def migrate(self) -> None:
        """Apply the migrations this file has not had yet, each in its own transaction."""
        current = self.schema_version()
        if current > len(MIGRATIONS):
            raise DatabaseError(
                f"database schema version {current} is newer than this service ({len(MIGRATIONS)})"
            )
        for version, script in enumerate(MIGRATIONS[current:], start=current + 1):
            with self.transaction() as conn:
                for statement in _statements(script):
                    conn.execute(statement)
                conn.execute("INSERT INTO schema_version (version) VALUES (?)", (version,))

    # -- missions ----------------------------------------------------------------------------------

    def save_mission(self, m: MissionRecord, conn: sqlite3.Connection | None = None) -> None:
        """Insert or update a mission and all its goals (in ``conn``'s transaction, or a new one)."""
        if conn is None:
            with self.transaction() as own:
                self._save_mission(own, m)
        else:
            self._save_mission(conn, m)

    def _save_mission(self, conn: sqlite3.Connection, m: MissionRecord) -> None:
        conn.execute(
            """
            INSERT INTO missions (id, robot_id, name, state, reason, detail, goal_tol_m, on_failure,
                                  created_at, created_s, started_s, ended_s, publish_count, planner)
            VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)
            ON CONFLICT (id) DO UPDATE SET
                state = excluded.state, reason = excluded.reason, detail = excluded.detail,
                started_s = excluded.started_s, ended_s = excluded.ended_s,
                publish_count = excluded.publish_count
            """,
            (
                m.id,
                m.robot_id,
                m.name,
                m.state.value,
                m.reason,
                m.detail,
                m.goal_tol_m,
                m.on_failure.value,
                m.created_at,
                m.created_s,
                m.started_s,
                m.ended_s,
                m.publish_count,
                m.planner.value if m.planner is not None else None,
            ),
        )
        for g in [*m.goals, m.safe_site]:
            conn.execute(
                """
                INSERT INTO goals (mission_id, idx, x, y, on_failure, state, final_x, final_y, error_m,
                                   started_s, ended_s, goal_tol_m, heading_rad)
                VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)
                ON CONFLICT (mission_id, idx) DO UPDATE SET
                    state = excluded.state, final_x = excluded.final_x, final_y = excluded.final_y,
                    error_m = excluded.error_m, started_s = excluded.started_s, ended_s = excluded.ended_s
                """,
                (
                    m.id,
                    g.index,
                    g.x,
                    g.y,
                    g.on_failure.value if g.on_failure else None,
                    g.state.value,
                    g.final[0] if g.final else None,
                    g.final[1] if g.final else None,
                    g.error_m,
                    g.started_s,
                    g.ended_s,
                    g.goal_tol_m,
                    g.heading_rad,
                ),
            )

    def get_mission(self, mission_id: str) -> MissionRecord | None:
        rows = self._query("SELECT * FROM missions WHERE id = ?", (mission_id,))
        if not rows:
            return None
        return self._load(rows[0])

    def list_missions(
        self, robot_id: str | None = None, states: Sequence[str] = (), limit: int = 50, offset: int = 0
    ) -> tuple[list[MissionRecord], int]:
        """Missions, newest first, and how many match in all."""
        where, params = self._mission_filter(robot_id, states)
        total = self._query(f"SELECT COUNT(*) FROM missions {where}", params)[0][0]
        rows = self._query(
            f"SELECT * FROM missions {where} ORDER BY created_at DESC, rowid DESC LIMIT ? OFFSET ?",
            [*params, limit, offset],
        )
        return [self._load(r) for r in rows], int(total)

    def live_missions(self, robot_id: str) -> list[MissionRecord]:
        """The missions of ``robot_id`` that have not ended (at most one in normal operation)."""
        live = [s.value for s in MissionState if s not in TERMINAL]
        return self.list_missions(robot_id, live, limit=100)[0]

    @staticmethod
    def _mission_filter(robot_id: str | None, states: Sequence[str]) -> tuple[str, list[Any]]:
        clauses: list[str] = []
        params: list[Any] = []
        if robot_id is not None:
            clauses.append("robot_id = ?")
            params.append(robot_id)
        if states:
            clauses.append(f"state IN ({', '.join('?' * len(states))})")
            params.extend(states)
        return ("WHERE " + " AND ".join(clauses)) if clauses else "", params

    def _load(self, row: sqlite3.Row) -> MissionRecord:
        goal_rows = self._query("SELECT * FROM goals WHERE mission_id = ? ORDER BY idx", (row["id"],))
        goals = [_goal(r) for r in goal_rows]
        site = next((g for g in goals if g.index == SAFE_SITE_INDEX), None)
        if site is None:
            raise DatabaseError(f"mission {row['id']} has no safe site row")
        fault_ids = [r[0] for r in self._query("SELECT id FROM faults WHERE mission_id = ?", (row["id"],))]
        return MissionRecord(
            id=row["id"],
            robot_id=row["robot_id"],
            name=row["name"],
            goals=[g for g in goals if g.index != SAFE_SITE_INDEX],
            safe_site=site,
            goal_tol_m=row["goal_tol_m"],
            on_failure=FailurePolicy(row["on_failure"]),
            state=MissionState(row["state"]),
            reason=row["reason"],
            detail=row["detail"],
            created_at=row["created_at"],
            created_s=row["created_s"],
            started_s=row["started_s"],
            ended_s=row["ended_s"],
            publish_count=row["publish_count"],
            fault_ids=fault_ids,
            planner=PlannerChoice(row["planner"]) if row["planner"] is not None else None,
        )

    # -- transitions and goal events ---------------------------------------------------------------

    def add_transition(self, conn: sqlite3.Connection, robot_id: str, t: Any, received_at: str) -> int:
        cur = conn.execute(
            """
            INSERT INTO transitions (robot_id, stamp_s, from_mode, to_mode, reason, detail, mission_id,
                                     goal_index, received_at)
            VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)
            """,
            (
                robot_id,
                t.stamp_s,
                t.from_mode.value,
                t.to_mode.value,
                t.reason,
                t.detail,
                t.mission_id,
                t.goal_index,
                received_at,
            ),
        )
        return self._pruned(conn, "transitions", int(cur.lastrowid or 0))

    def last_transition_id(self) -> int:
        row = self._query("SELECT MAX(id) FROM transitions")[0]
        return int(row[0]) if row[0] is not None else 0

    def list_transitions(
        self,
        robot_id: str | None = None,
        mission_id: str | None = None,
        after_id: int = 0,
        limit: int = 100,
        newest_first: bool = True,
    ) -> list[TransitionRow]:
        where, params = _robot_mission_filter(robot_id, mission_id, ["id > ?"], [after_id])
        order = "DESC" if newest_first else "ASC"
        rows = self._query(
            f"SELECT * FROM transitions WHERE {where} ORDER BY id {order} LIMIT ?", [*params, limit]
        )
        return [_transition(r) for r in rows]

    def count_transitions(self, robot_id: str | None = None, mission_id: str | None = None) -> int:
        where, params = _robot_mission_filter(robot_id, mission_id)
        return int(self._query(f"SELECT COUNT(*) FROM transitions WHERE {where}", params)[0][0])

    def reaction_to(
        self, fault: FaultRow, applied_s: float, window_s: float, limit: int = 10
    ) -> list[TransitionRow]:
        """Supervisor transitions after a fault took effect (robot time), newer than its injection.

        A fault that belongs to a mission only counts that mission's transitions (and the supervisor's
        id-less ones, such as the end of a cancel), so the next mission's log is not its reaction.
        """
        mission_clause = "AND mission_id IN (?, '')" if fault.mission_id else ""
        params: list[Any] = [fault.transition_mark, fault.robot_id, applied_s - 1e-9, applied_s + window_s]
        if fault.mission_id:
            params.append(fault.mission_id)
        rows = self._query(
            f"""
            SELECT * FROM transitions
            WHERE id > ? AND robot_id = ? AND stamp_s >= ? AND stamp_s <= ?
              AND reason NOT LIKE '%_rejected' {mission_clause}
            ORDER BY id ASC LIMIT ?
            """,
            [*params, limit],
        )
        return [_transition(r) for r in rows]

    def add_goal_event(self, conn: sqlite3.Connection, robot_id: str, e: Any, received_at: str) -> None:
        cur = conn.execute(
            """
            INSERT INTO goal_events (robot_id, mission_id, goal_index, is_safe_site, status, final_x,
                                     final_y, error_m, stamp_s, received_at)
            VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)
            """,
            (
                robot_id,
                e.mission_id,
                e.goal_index,
                int(e.is_safe_site),
                e.status.value,
                e.final.x,
                e.final.y,
                e.error_m,
                e.stamp_s,
                received_at,
            ),
        )
        self._pruned(conn, "goal_events", int(cur.lastrowid or 0))

    # -- mission history ---------------------------------------------------------------------------

    def add_samples(self, rows: Sequence[SampleRow]) -> None:
        """Store a batch of samples in one transaction and keep the table within ``max_samples`` rows."""
        if not rows:
            return
        marks = ", ".join("?" * (len(SAMPLE_COLUMNS) + 1))
        with self.transaction() as conn:
            conn.executemany(
                f"INSERT INTO samples (mission_id, {', '.join(SAMPLE_COLUMNS)}) VALUES ({marks})",
                [(r.mission_id, *r.values()) for r in rows],
            )
            last = conn.execute("SELECT MAX(id) FROM samples").fetchone()[0]
            if last is not None and last > self.max_samples:
                # Ids only grow (AUTOINCREMENT): the newest max_samples rows are the ids above this one.
                conn.execute("DELETE FROM samples WHERE id <= ?", (int(last) - self.max_samples,))

    def count_samples(self, mission_id: str) -> int:
        return int(self._query("SELECT COUNT(*) FROM samples WHERE mission_id = ?", (mission_id,))[0][0])

    def list_samples(self, mission_id: str, max_samples: int | None = None) -> list[SampleRow]:
        """A mission's samples in the order they were taken; at most ``max_samples``, spread evenly over
        the whole history (the first and the last always among them)."""
        if max_samples is None:
            return [row for page in self.sample_pages(mission_id) for row in page]
        ids = [
            int(r[0])
            for r in self._query("SELECT id FROM samples WHERE mission_id = ? ORDER BY id", (mission_id,))
        ]
        chosen = [ids[i] for i in evenly_spaced(len(ids), max_samples)]
        rows = self._query(
            "SELECT * FROM samples WHERE id IN (SELECT value FROM json_each(?)) ORDER BY id",
            (json.dumps(chosen),),
        )
        return [_sample(r) for r in rows]

    def sample_pages(self, mission_id: str, page: int = SAMPLE_PAGE) -> Iterator[list[SampleRow]]:
        """A mission's whole history, :data:`SAMPLE_PAGE` rows at a time (memory stays bounded)."""
        after = 0
        while True:
            rows = self._query(
                "SELECT * FROM samples WHERE mission_id = ? AND id > ? ORDER BY id LIMIT ?",
                (mission_id, after, page),
            )
            if not rows:
                return
            yield [_sample(r) for r in rows]
            after = int(rows[-1]["id"])

    # -- faults ------------------------------------------------------------------------------------

    def add_fault(self, conn: sqlite3.Connection, f: FaultRow) -> None:
        conn.execute(
            """
            INSERT INTO faults (id, robot_id, mission_id, kind, wheel, magnitude, duration_s, trigger,
                                bus_trigger, created_at, created_s, transition_mark)
            VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)
            """,
            (
                f.id,
                f.robot_id,
                f.mission_id,
                f.kind,
                f.wheel,
                f.magnitude,
                f.duration_s,
                json.dumps(f.trigger),
                json.dumps(f.bus_trigger),
                f.created_at,
                f.created_s,
                f.transition_mark,
            ),
        )

    def fault_exists(self, fault_id: str) -> bool:
        return bool(self._query("SELECT 1 FROM faults WHERE id = ?", (fault_id,)))

    def add_fault_event(
        self, conn: sqlite3.Connection, fault_id: str, service: str, action: str, stamp_s: float, at: str
    ) -> None:
        cur = conn.execute(
            "INSERT INTO fault_events (fault_id, service, action, stamp_s, received_at) "
            "VALUES (?, ?, ?, ?, ?)",
            (fault_id, service, action, stamp_s, at),
        )
        self._pruned(conn, "fault_events", int(cur.lastrowid or 0))

    def get_fault(self, fault_id: str) -> FaultRow | None:
        rows = self._query("SELECT * FROM faults WHERE id = ?", (fault_id,))
        return self._fault(rows[0]) if rows else None

    def list_faults(
        self, robot_id: str | None = None, mission_id: str | None = None, limit: int = 50, offset: int = 0
    ) -> tuple[list[FaultRow], int]:
        where, params = _robot_mission_filter(robot_id, mission_id)
        total = int(self._query(f"SELECT COUNT(*) FROM faults WHERE {where}", params)[0][0])
        rows = self._query(
            f"SELECT * FROM faults WHERE {where} ORDER BY created_at DESC, rowid DESC LIMIT ? OFFSET ?",
            [*params, limit, offset],
        )
        return [self._fault(r) for r in rows], total

    def _fault(self, row: sqlite3.Row) -> FaultRow:
        events = tuple(
            FaultEventRow(r["service"], cast(FaultAction, r["action"]), r["stamp_s"], r["received_at"])
            for r in self._query("SELECT * FROM fault_events WHERE fault_id = ? ORDER BY id", (row["id"],))
        )
        return FaultRow(
            id=row["id"],
            robot_id=row["robot_id"],
            mission_id=row["mission_id"],
            kind=row["kind"],
            wheel=row["wheel"],
            magnitude=row["magnitude"],
            duration_s=row["duration_s"],
            trigger=json.loads(row["trigger"]),
            bus_trigger=json.loads(row["bus_trigger"]),
            created_at=row["created_at"],
            created_s=row["created_s"],
            transition_mark=row["transition_mark"],
            events=events,
        )


def evenly_spaced(n: int, k: int) -> list[int]:
    """``k`` indices of ``range(n)`` spread evenly, first and last included (all of them if n <= k)."""
    if n <= k:
        return list(range(n))
    if k == 1:
        return [n - 1]
    # (n - 1) / (k - 1) > 1, so the rounded positions are distinct: exactly k of them.
    return [round(i * (n - 1) / (k - 1)) for i in range(k)]


def _four(r: sqlite3.Row, prefix: str) -> Four | None:
    values = [r[f"{prefix}{i}"] for i in range(4)]
    if any(v is None for v in values):
        return None
    return (float(values[0]), float(values[1]), float(values[2]), float(values[3]))


def _sample(r: sqlite3.Row) -> SampleRow:
    return SampleRow(
        mission_id=r["mission_id"],
        robot_s=r["robot_s"],
        x=r["x"],
        y=r["y"],
        theta=r["theta"],
        v_ref=r["v_ref"],
        omega_ref=r["omega_ref"],
        v_cmd=r["v_cmd"],
        omega_cmd=r["omega_cmd"],
        v_meas=r["v_meas"],
        omega_meas=r["omega_meas"],
        wheel_speed_mps=_four(r, "wheel_speed_"),
        u=_four(r, "u_"),
        mode=r["mode"],
        rho=r["rho"],
        E=r["E"],
        O=r["O"],
        circle_x=r["circle_x"],
        circle_y=r["circle_y"],
    )


def _statements(script: str) -> list[str]:
    return [s.strip() for s in script.split(";") if s.strip()]


def _goal(r: sqlite3.Row) -> GoalRecord:
    final = (r["final_x"], r["final_y"]) if r["final_x"] is not None and r["final_y"] is not None else None
    return GoalRecord(
        index=r["idx"],
        x=r["x"],
        y=r["y"],
        on_failure=FailurePolicy(r["on_failure"]) if r["on_failure"] else None,
        state=GoalState(r["state"]),
        final=final,
        error_m=r["error_m"],
        started_s=r["started_s"],
        ended_s=r["ended_s"],
        goal_tol_m=r["goal_tol_m"],
        heading_rad=r["heading_rad"],
    )


def _transition(r: sqlite3.Row) -> TransitionRow:
    return TransitionRow(
        id=r["id"],
        robot_id=r["robot_id"],
        stamp_s=r["stamp_s"],
        from_mode=r["from_mode"],
        to_mode=r["to_mode"],
        reason=r["reason"],
        detail=r["detail"],
        mission_id=r["mission_id"],
        goal_index=r["goal_index"],
        received_at=r["received_at"],
    )


def _robot_mission_filter(
    robot_id: str | None,
    mission_id: str | None,
    clauses: list[str] | None = None,
    params: list[Any] | None = None,
) -> tuple[str, list[Any]]:
    """A WHERE condition (never empty) and its parameters: ``clauses`` plus the optional robot and mission."""
    clauses, params = list(clauses or ["1 = 1"]), list(params or [])
    for column, value in (("robot_id", robot_id), ("mission_id", mission_id)):
        if value is not None:
            clauses.append(f"{column} = ?")
            params.append(value)
    return " AND ".join(clauses), params
