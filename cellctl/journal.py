"""Crash-safe task journal: SQLite in WAL mode with synchronous=FULL.

Every accepted task is written (and fsynced) before it is acknowledged; every motion step is written
before it is sent and marked after it completes, so after a crash a half-done motion is visible and
never replayed blindly.
"""
from __future__ import annotations

import json
import sqlite3
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

TASK_STATES = ("accepted", "running", "succeeded", "failed", "cancelled")
FINAL_STATES = ("succeeded", "failed", "cancelled")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS tasks (
    task_id     TEXT PRIMARY KEY,
    request_id  TEXT UNIQUE NOT NULL,
    type        TEXT NOT NULL,
    params      TEXT NOT NULL,
    status      TEXT NOT NULL CHECK (status IN ('accepted','running','succeeded','failed','cancelled')),
    error       TEXT,
    seq         INTEGER NOT NULL,
    created     REAL NOT NULL,
    updated     REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS steps (
    step_id     INTEGER PRIMARY KEY AUTOINCREMENT,
    task_id     TEXT NOT NULL REFERENCES tasks(task_id),
    name        TEXT NOT NULL,
    detail      TEXT NOT NULL,
    status      TEXT NOT NULL CHECK (status IN ('sent','done','failed','interrupted')),
    result      TEXT,
    started     REAL NOT NULL,
    finished    REAL
);
CREATE TABLE IF NOT EXISTS items (
    task_id     TEXT NOT NULL REFERENCES tasks(task_id),
    idx         INTEGER NOT NULL,
    item        TEXT NOT NULL,
    PRIMARY KEY (task_id, idx)
);
CREATE INDEX IF NOT EXISTS tasks_status ON tasks(status, seq);
CREATE INDEX IF NOT EXISTS steps_task ON steps(task_id, step_id);
"""


@dataclass
class TaskRecord:
    task_id: str
    request_id: str
    type: str
    params: dict
    status: str
    error: str | None
    created: float
    updated: float


class Journal:
    """One connection, serialised by a lock (SQLite connections are not shared across threads here)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None, timeout=10)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.executescript(_SCHEMA)

    def close(self) -> None:
        with self._lock:
            try:
                self._db.close()
            except sqlite3.Error:
                pass

    def _tx(self, fn):
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                out = fn(self._db)
                self._db.execute("COMMIT")
                return out
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    # ------------------------------------------------------------ tasks
    def accept(self, request_id: str, type_: str, params: dict) -> tuple[str, bool]:
        """Journal a task durably. Returns (task_id, created); the same request_id gives the same
        task_id and created=False."""
        def fn(db):
            row = db.execute("SELECT task_id FROM tasks WHERE request_id=?", (request_id,)).fetchone()
            if row:
                return row[0], False
            task_id = uuid.uuid4().hex[:16]
            now = time.time()
            seq = db.execute("SELECT COALESCE(MAX(seq), 0) + 1 FROM tasks").fetchone()[0]
            db.execute("INSERT INTO tasks VALUES (?,?,?,?,?,?,?,?,?)",
                       (task_id, request_id, type_, json.dumps(params), "accepted", None, seq, now, now))
            return task_id, True
        return self._tx(fn)

    def set_status(self, task_id: str, status: str, error: str | None = None) -> None:
        if status not in TASK_STATES:
            raise ValueError(f"bad task status {status!r}")

        def fn(db):
            cur = db.execute("SELECT status FROM tasks WHERE task_id=?", (task_id,)).fetchone()
            if cur is None:
                raise KeyError(task_id)
            if cur[0] in FINAL_STATES:
                raise ValueError(f"task {task_id} already {cur[0]}")
            db.execute("UPDATE tasks SET status=?, error=?, updated=? WHERE task_id=?",
                       (status, error, time.time(), task_id))
        self._tx(fn)

    def get(self, task_id: str) -> TaskRecord | None:
        with self._lock:
            row = self._db.execute("SELECT task_id, request_id, type, params, status, error, created, updated "
                                   "FROM tasks WHERE task_id=?", (task_id,)).fetchone()
        return None if row is None else TaskRecord(row[0], row[1], row[2], json.loads(row[3]), *row[4:])

    def by_status(self, *statuses: str) -> list[TaskRecord]:
        q = ",".join("?" * len(statuses))
        with self._lock:
            rows = self._db.execute("SELECT task_id, request_id, type, params, status, error, created, updated "
                                    f"FROM tasks WHERE status IN ({q}) ORDER BY seq", statuses).fetchall()
        return [TaskRecord(r[0], r[1], r[2], json.loads(r[3]), *r[4:]) for r in rows]

    def next_accepted(self) -> TaskRecord | None:
        rows = self.by_status("accepted")
        return rows[0] if rows else None

    # ------------------------------------------------------------ steps and items
    def begin_step(self, task_id: str, name: str, detail: dict) -> int:
        """Journal a motion step before it is sent."""
        def fn(db):
            cur = db.execute("INSERT INTO steps (task_id, name, detail, status, started) VALUES (?,?,?,?,?)",
                             (task_id, name, json.dumps(detail), "sent", time.time()))
            return cur.lastrowid
        return self._tx(fn)

    def end_step(self, step_id: int, ok: bool, result: dict | None = None) -> None:
        self._tx(lambda db: db.execute("UPDATE steps SET status=?, result=?, finished=? WHERE step_id=?",
                                       ("done" if ok else "failed", json.dumps(result or {}), time.time(), step_id)))

    def steps(self, task_id: str) -> list[dict]:
        with self._lock:
            rows = self._db.execute("SELECT step_id, name, detail, status, result, started, finished FROM steps "
                                    "WHERE task_id=? ORDER BY step_id", (task_id,)).fetchall()
        return [{"step_id": r[0], "name": r[1], "detail": json.loads(r[2]), "status": r[3],
                 "result": json.loads(r[4]) if r[4] else None, "started": r[5], "finished": r[6]} for r in rows]

    def add_item(self, task_id: str, item: dict) -> None:
        def fn(db):
            idx = db.execute("SELECT COALESCE(MAX(idx), -1) + 1 FROM items WHERE task_id=?", (task_id,)).fetchone()[0]
            db.execute("INSERT INTO items VALUES (?,?,?)", (task_id, idx, json.dumps(item)))
        self._tx(fn)

    def items(self, task_id: str) -> list[dict]:
        with self._lock:
            rows = self._db.execute("SELECT item FROM items WHERE task_id=? ORDER BY idx", (task_id,)).fetchall()
        return [json.loads(r[0]) for r in rows]

    # ------------------------------------------------------------ recovery
    def recover(self) -> list[TaskRecord]:
        """After a crash or stop: tasks left 'running' are failed (their half-done motion step is
        marked interrupted, never replayed); 'accepted' tasks stay queued. Returns the failed ones."""
        running = self.by_status("running")

        def fn(db):
            for t in running:
                db.execute("UPDATE steps SET status='interrupted', finished=? WHERE task_id=? AND status='sent'",
                           (time.time(), t.task_id))
                db.execute("UPDATE tasks SET status='failed', error=?, updated=? WHERE task_id=?",
                           ("interrupted: the daemon stopped while this task ran; not resumed automatically",
                            time.time(), t.task_id))
        self._tx(fn)
        return running

    def result(self, task_id: str) -> dict | None:
        """The TaskResult message of a finished task (None if unknown or not finished)."""
        t = self.get(task_id)
        if t is None or t.status not in FINAL_STATES:
            return None
        return {"task_id": t.task_id, "request_id": t.request_id, "type": t.type, "status": t.status,
                "error": t.error, "items": self.items(task_id)}
