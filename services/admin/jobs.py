"""Background jobs (server-side checkpoint-DB builds) as rows of the catalogue's SQLite file.

A job is queued -> running -> succeeded | failed. Progress (stage, done / total) is written as the
worker goes, so it is readable from any request and survives a restart; a job that was queued or
running when the admin stopped can never finish, so startup marks it failed with that reason.
"""

from __future__ import annotations

import enum
import json
import sqlite3
import threading
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.admin.catalog import CATALOG_FILE, NotFound
from services.safeguard.store import now_unix_ms

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
  id TEXT PRIMARY KEY, kind TEXT NOT NULL, artifact_kind TEXT NOT NULL, artifact_name TEXT NOT NULL,
  request TEXT NOT NULL, status TEXT NOT NULL, stage TEXT NOT NULL, done INTEGER NOT NULL,
  total INTEGER NOT NULL, message TEXT NOT NULL, version TEXT, created_unix_ms INTEGER NOT NULL,
  updated_unix_ms INTEGER NOT NULL, finished_unix_ms INTEGER);
CREATE INDEX IF NOT EXISTS jobs_created ON jobs (created_unix_ms);
"""
_COLUMNS = (
    "id, kind, artifact_kind, artifact_name, request, status, stage, done, total, message, version, "
    "created_unix_ms, updated_unix_ms, finished_unix_ms"
)


LOST = "the admin stopped before this job finished"


class JobStatus(enum.StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"


@dataclass(frozen=True, slots=True)
class Job:
    """One job. request_json: the accepted request as JSON text (what was asked, for the record).
    done / total: units of the current stage (episodes while extracting features); version: the
    artifact version it produced (succeeded only)."""

    id: str
    kind: str
    artifact_kind: str
    artifact_name: str
    request_json: str
    status: JobStatus
    stage: str
    done: int
    total: int
    message: str
    version: str | None
    created_unix_ms: int
    updated_unix_ms: int
    finished_unix_ms: int | None

    @property
    def fraction(self) -> float:
        if self.status is JobStatus.SUCCEEDED:
            return 1.0
        return self.done / self.total if self.total > 0 else 0.0

    def to_json(self) -> dict[str, object]:
        return {
            "id": self.id,
            "kind": self.kind,
            "artifact": {"kind": self.artifact_kind, "name": self.artifact_name},
            "status": self.status.value,
            "stage": self.stage,
            "progress": {"done": self.done, "total": self.total, "fraction": round(self.fraction, 4)},
            "message": self.message,
            "version": self.version,
            "request": json.loads(self.request_json),
            "created_unix_ms": self.created_unix_ms,
            "updated_unix_ms": self.updated_unix_ms,
            "finished_unix_ms": self.finished_unix_ms,
        }


class JobStore:
    """Thread-safe; its own connection to the catalogue file (WAL lets it sit beside `Catalog`'s)."""

    def __init__(self, data_dir: Path) -> None:
        data_dir.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(
            data_dir / CATALOG_FILE, check_same_thread=False, isolation_level=None, timeout=10
        )
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(_SCHEMA)

    def close(self) -> None:
        self._db.close()

    def create(self, kind: str, artifact_kind: str, artifact_name: str, request: Mapping[str, object]) -> Job:
        job_id = uuid.uuid4().hex
        now = now_unix_ms()
        with self._lock:
            self._db.execute(
                f"INSERT INTO jobs ({_COLUMNS}) VALUES (?, ?, ?, ?, ?, ?, ?, 0, 0, '', NULL, ?, ?, NULL)",
                (job_id, kind, artifact_kind, artifact_name, json.dumps(dict(request), sort_keys=True),
                 JobStatus.QUEUED.value, "queued", now, now),
            )  # fmt: skip
        return self.get(job_id)

    def _update(self, job_id: str, sql: str, params: tuple[object, ...]) -> None:
        with self._lock:
            self._db.execute(
                f"UPDATE jobs SET {sql}, updated_unix_ms=? WHERE id=?", (*params, now_unix_ms(), job_id)
            )

    def progress(self, job_id: str, stage: str, done: int | None = None, total: int | None = None) -> None:
        """Mark running and record the stage and, when given, the units done of total."""
        self._update(
            job_id,
            "status=?, stage=?, done=COALESCE(?, done), total=COALESCE(?, total)",
            (JobStatus.RUNNING.value, stage, done, total),
        )

    def succeed(self, job_id: str, version: str, message: str) -> None:
        self._update(
            job_id,
            "status=?, stage='done', done=total, version=?, message=?, finished_unix_ms=?",
            (JobStatus.SUCCEEDED.value, version, message, now_unix_ms()),
        )

    def fail(self, job_id: str, message: str) -> None:
        self._update(
            job_id,
            "status=?, message=?, finished_unix_ms=?",
            (JobStatus.FAILED.value, message, now_unix_ms()),
        )

    def fail_unfinished(self, message: str) -> int:
        """Fail every queued or running job (none can finish after a restart); returns how many."""
        now = now_unix_ms()
        with self._lock:
            cur = self._db.execute(
                "UPDATE jobs SET status=?, message=?, finished_unix_ms=?, updated_unix_ms=? "
                "WHERE status IN (?, ?)",
                (JobStatus.FAILED.value, message, now, now, JobStatus.QUEUED.value, JobStatus.RUNNING.value),
            )
            return cur.rowcount

    def count_unfinished(self) -> int:
        with self._lock:
            row = self._db.execute(
                "SELECT COUNT(*) FROM jobs WHERE status IN (?, ?)",
                (JobStatus.QUEUED.value, JobStatus.RUNNING.value),
            ).fetchone()
            return int(row[0])

    def counts(self) -> dict[JobStatus, int]:
        with self._lock:
            rows = self._db.execute("SELECT status, COUNT(*) FROM jobs GROUP BY status").fetchall()
        found = {JobStatus(s): int(n) for s, n in rows}
        return {s: found.get(s, 0) for s in JobStatus}

    @staticmethod
    def _job(row: tuple[Any, ...]) -> Job:
        (id_, kind, akind, aname, request, status, stage, done, total, message, version, created, updated,
         finished) = row  # fmt: skip
        return Job(
            str(id_), str(kind), str(akind), str(aname), str(request), JobStatus(str(status)), str(stage),
            int(done), int(total), str(message), None if version is None else str(version),
            int(created), int(updated), None if finished is None else int(finished),
        )  # fmt: skip

    def get(self, job_id: str) -> Job:
        with self._lock:
            row = self._db.execute(f"SELECT {_COLUMNS} FROM jobs WHERE id=?", (job_id,)).fetchone()
        if row is None:
            raise NotFound(f"no job {job_id!r}")
        return self._job(row)

    def list(self, limit: int = 100) -> list[Job]:
        """Most recent first."""
        with self._lock:
            rows = self._db.execute(
                f"SELECT {_COLUMNS} FROM jobs ORDER BY created_unix_ms DESC, rowid DESC LIMIT ?", (limit,)
            ).fetchall()
        return [self._job(r) for r in rows]
