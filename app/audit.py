"""The persistent audit log: every proposal, approval, rejection, command, acknowledgement
and result, in one SQLite file in the station's data folder. It survives restarts."""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any, Iterator

_SCHEMA = """
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    ts REAL NOT NULL,            -- seconds since the epoch
    kind TEXT NOT NULL,          -- proposal, approval, rejection, command, ack, done, result, estop, ...
    proposal_id TEXT,
    move_id TEXT,
    who TEXT,                    -- operator name or token role; "auto" for auto mode
    detail TEXT NOT NULL         -- JSON
);
CREATE INDEX IF NOT EXISTS events_proposal ON events (proposal_id);
"""


class AuditError(RuntimeError):
    """An event that must be recorded before its action (a command's write-ahead, an
    approval) could not be: the action is not taken."""


COLUMNS = "id, ts, kind, proposal_id, move_id, who, detail"  # an event's, as ``_event`` reads them


def _event(row: tuple) -> dict:
    return {"id": row[0], "ts": row[1], "kind": row[2], "proposal_id": row[3], "move_id": row[4], "who": row[5],
            "detail": json.loads(row[6])}


class AuditLog:
    """Append-only event log in ``path`` (created with its folder if missing).

    A write that fails (a full disk, an I/O error) never stops the station: the event is
    counted as lost and the failure named (``status()``: on ``/status`` and the page), except
    for the events an action must not run without (``required``), which raise
    ``AuditError`` so that the action is not taken.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.executescript(_SCHEMA)
        self._lock = threading.Lock()
        # Readers on a connection of their own: a long read (a client's history) never holds
        # up a write (the e-stop's record); WAL lets both run at once.
        self._reader = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._read_lock = threading.Lock()
        self.lost = 0  # events that could not be written
        self.error = ""  # the last write's failure, until a write succeeds again

    def record(self, kind: str, *, proposal_id: str | None = None, move_id: str | None = None,
               who: str | None = None, required: bool = False, **detail: Any) -> int:
        """Append one event; returns its id (0 when it could not be written).

        Raises:
            AuditError: ``required`` and the write failed (the event is counted as lost too).
        """
        row = (time.time(), kind, proposal_id, move_id, who, json.dumps(detail, default=_jsonable))
        with self._lock:
            try:
                cur = self._db.execute(
                    "INSERT INTO events (ts, kind, proposal_id, move_id, who, detail) VALUES (?, ?, ?, ?, ?, ?)", row)
            except sqlite3.Error as exc:
                self.lost += 1
                self.error = (f"audit log {self.path}: {exc} ({self.lost} event{'s' if self.lost != 1 else ''} "
                              f"not recorded; the last: {kind})")
                if required:
                    raise AuditError(f"{self.error}: {kind} not taken") from None
                return 0
            self.error = ""
            return int(cur.lastrowid)

    def status(self) -> dict:
        """``writing`` (the last write succeeded), ``lost`` events and the last ``error``."""
        return {"path": str(self.path), "writing": not self.error, "lost": self.lost, "error": self.error}

    def events(self, *, limit: int = 200, kind: str | None = None, proposal_id: str | None = None) -> list[dict]:
        """The newest events first."""
        query = f"SELECT {COLUMNS} FROM events"
        where, args = [], []
        if kind is not None:
            where.append("kind = ?")
            args.append(kind)
        if proposal_id is not None:
            where.append("proposal_id = ?")
            args.append(proposal_id)
        if where:
            query += " WHERE " + " AND ".join(where)
        query += " ORDER BY id DESC LIMIT ?"
        args.append(limit)
        with self._read_lock:
            rows = self._reader.execute(query, args).fetchall()
        return [_event(r) for r in rows]

    def pages(self, newest: int, size: int = 500) -> Iterator[list[dict]]:
        """The newest ``newest`` events as they are now, oldest first, ``size`` at a time:
        each page is a read of its own, so a long export never holds the log (nor the
        memory) for long."""
        with self._read_lock:
            first, last = self._reader.execute(
                "SELECT MIN(id), MAX(id) FROM (SELECT id FROM events ORDER BY id DESC LIMIT ?)", (newest,)).fetchone()
        after = (first or 1) - 1
        while last is not None and after < last:
            with self._read_lock:
                rows = self._reader.execute(f"SELECT {COLUMNS} FROM events WHERE id > ? AND id <= ? ORDER BY id LIMIT ?",
                                            (after, last, size)).fetchall()
            if not rows:
                return
            yield [_event(r) for r in rows]
            after = rows[-1][0]

    def unfinished_commands(self) -> list[dict]:
        """The move commands with no outcome recorded and not yet reconciled (a stop, or a
        kill, while they ran), oldest first, each with the sequence number its ``ack`` gave and
        the boot id of the controller it was sent to."""
        query = """
            SELECT c.id, c.ts, c.proposal_id, c.move_id, json_extract(c.detail, '$.step'),
                   json_extract(c.detail, '$.arm'), json_extract(c.detail, '$.boot'),
                   (SELECT json_extract(a.detail, '$.seq') FROM events a WHERE a.kind = 'ack'
                        AND a.move_id = c.move_id AND json_extract(a.detail, '$.step') = json_extract(c.detail, '$.step'))
            FROM events c
            WHERE c.kind = 'command' AND c.move_id IS NOT NULL AND NOT EXISTS (
                SELECT 1 FROM events o WHERE o.kind IN ('outcome', 'interrupted') AND o.move_id = c.move_id
                    AND json_extract(o.detail, '$.step') = json_extract(c.detail, '$.step'))
            ORDER BY c.id"""
        with self._read_lock:
            rows = self._reader.execute(query).fetchall()
        return [{"id": r[0], "ts": r[1], "proposal_id": r[2], "move_id": r[3], "step": r[4], "arm": r[5],
                 "boot": r[6], "seq": r[7]} for r in rows]

    def close(self) -> None:
        with self._read_lock:
            self._reader.close()
        with self._lock:
            self._db.close()


def _jsonable(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    if hasattr(value, "value"):
        return value.value
    return str(value)
