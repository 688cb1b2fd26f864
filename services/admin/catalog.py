"""Durable, content-addressed artifact versions and their aliases.

Files live at ``<data_dir>/blobs/<kind>/<version>/<file>``: written to a temporary directory,
fsynced, then renamed into place (a crash leaves either nothing or the whole version). The
catalogue (versions, aliases) is SQLite, whose transactions make an alias move atomic. A version
becomes visible only after its files are in place and it validated, so a malformed upload
changes nothing.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sqlite3
import tempfile
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from services.common.artifacts import (
    DEFAULT_ALIAS,
    NAME_RE,
    VERSION_RE,
    ArtifactInvalid,
    ArtifactKind,
    artifact_digest,
    parse_calibration,
    parse_checkpoint_db,
)
from services.safeguard.store import now_unix_ms

_SCHEMA = """
CREATE TABLE IF NOT EXISTS versions (
  kind TEXT NOT NULL, name TEXT NOT NULL, version TEXT NOT NULL, created_unix_ms INTEGER NOT NULL,
  size_bytes INTEGER NOT NULL, summary TEXT NOT NULL, PRIMARY KEY (kind, name, version));
CREATE TABLE IF NOT EXISTS aliases (
  kind TEXT NOT NULL, name TEXT NOT NULL, alias TEXT NOT NULL, version TEXT NOT NULL,
  updated_unix_ms INTEGER NOT NULL, PRIMARY KEY (kind, name, alias),
  FOREIGN KEY (kind, name, version) REFERENCES versions (kind, name, version));
"""
CATALOG_FILE = "catalog.sqlite3"  # also holds the jobs table (`services.admin.jobs`)


class CatalogError(Exception):
    pass


class NotFound(CatalogError):
    pass


class Conflict(CatalogError):
    pass


@dataclass(frozen=True, slots=True)
class ArtifactSummary:
    """What validation found: policy_digest always; DBs: n_slots, feature_dim; calibrations:
    chunk_size, action_dim, threshold (+inf as the string "inf" in JSON)."""

    policy_digest: str
    n_slots: int | None = None
    feature_dim: int | None = None
    slot_names: tuple[str, ...] = ()
    chunk_size: int | None = None
    action_dim: int | None = None
    threshold: float | None = None
    mode: str | None = None

    def to_json(self) -> dict[str, object]:
        d: dict[str, object] = {"policy_digest": self.policy_digest}
        if self.n_slots is not None:
            d |= {
                "n_slots": self.n_slots,
                "feature_dim": self.feature_dim,
                "slot_names": list(self.slot_names),
            }
        if self.chunk_size is not None:
            t = self.threshold
            d |= {
                "chunk_size": self.chunk_size,
                "action_dim": self.action_dim,
                "threshold": t if t is None or (t == t and abs(t) != float("inf")) else str(t),
                "mode": self.mode,
            }
        return d


@dataclass(frozen=True, slots=True)
class VersionInfo:
    kind: ArtifactKind
    name: str
    version: str
    created_unix_ms: int
    size_bytes: int
    summary: dict[str, object]
    aliases: tuple[str, ...]

    def to_json(self) -> dict[str, object]:
        return {
            "kind": self.kind.value,
            "name": self.name,
            "version": self.version,
            "created_unix_ms": self.created_unix_ms,
            "size_bytes": self.size_bytes,
            "files": list(self.kind.files),
            "summary": self.summary,
            "aliases": list(self.aliases),
        }


def validate(
    kind: ArtifactKind,
    files: Mapping[str, bytes],
    *,
    expect_policy_digest: str | None = None,
    expect_feature_dim: int | None = None,
) -> ArtifactSummary:
    """Parse and check an upload (shapes, finiteness, unit norms, digests); raises ArtifactInvalid."""
    if set(files) != set(kind.files):
        raise ArtifactInvalid(f"{kind.value} needs exactly the files {list(kind.files)}, got {sorted(files)}")
    if kind is ArtifactKind.CHECKPOINT_DB:
        db = parse_checkpoint_db(files)
        summary = ArtifactSummary(db.policy_digest, db.n_slots, db.feature_dim, db.slot_names)
        if expect_feature_dim is not None and db.feature_dim != expect_feature_dim:
            raise ArtifactInvalid(f"feature_dim {db.feature_dim} != expected {expect_feature_dim}")
    else:
        cal = parse_calibration(files)
        summary = ArtifactSummary(
            cal.policy_digest,
            chunk_size=cal.chunk_size,
            action_dim=cal.action_dim,
            threshold=cal.threshold,
            mode=cal.mode.value,
        )
    if not VERSION_RE.match(summary.policy_digest):
        raise ArtifactInvalid(f"policy_digest {summary.policy_digest!r} is not a sha-256 hex digest")
    if expect_policy_digest is not None and summary.policy_digest != expect_policy_digest:
        raise ArtifactInvalid(f"made for policy {summary.policy_digest}, expected {expect_policy_digest}")
    return summary


def publish(
    catalog: Catalog,
    kind: ArtifactKind,
    name: str,
    files: Mapping[str, bytes],
    *,
    expect_policy_digest: str | None = None,
    expect_feature_dim: int | None = None,
    alias: str | None = None,
) -> VersionInfo:
    """The one way a version becomes visible (uploads and server-side builds): validate, store
    content-addressed, then move ``alias`` (if given) to it in one transaction. Blocking."""
    summary = validate(
        kind, files, expect_policy_digest=expect_policy_digest, expect_feature_dim=expect_feature_dim
    )
    if alias:
        check_aliasable(kind, summary.to_json(), alias)  # before anything is stored
    info = catalog.put(kind, name, files, summary)
    if alias:
        info = catalog.set_alias(kind, name, alias, info.version)
    return info


def check_aliasable(kind: ArtifactKind, summary: Mapping[str, object], alias: str) -> None:
    """``production`` is what sessions open by when they name no alias (``name`` =
    ``name@production``): refuse to point it at a calibration that can never alarm (a threshold of
    +inf: too few scores for its alpha). Other aliases may (``rewind calibrate --placeholder``'s
    calibration for the monitor sessions that record a robot's first episodes, e.g. ``@monitor``)."""
    if kind is not ArtifactKind.CALIBRATION or alias != DEFAULT_ALIAS:
        return
    t = summary.get("threshold")
    if not isinstance(t, int | float) or isinstance(t, bool) or not math.isfinite(t):
        raise ArtifactInvalid(
            f"calibration threshold is {t!r}, not a finite number: it would never flag a failure "
            f"(too few calibration scores for its alpha); it may be stored, and aliased other than {DEFAULT_ALIAS!r}"
        )


class Catalog:
    """Thread-safe (one lock; the admin's writes are rare and small).

    ``_blobs`` orders the writers of blob directories: a version's files and its row appear
    together, and a blob is removed only together with its last row, so an upload of the same
    bytes racing a delete can never leave a listed version without its files. (One admin process
    per data directory: the locks are in-process.)
    """

    def __init__(self, data_dir: Path) -> None:
        self.root = data_dir
        (self.root / "blobs").mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._blobs = threading.Lock()  # taken before ``_lock``, never after
        self._db = sqlite3.connect(self.root / CATALOG_FILE, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.executescript(_SCHEMA)

    def close(self) -> None:
        self._db.close()

    def ping(self) -> None:
        with self._lock:
            self._db.execute("SELECT 1").fetchone()

    @staticmethod
    def _check_name(name: str) -> None:
        if not NAME_RE.match(name):
            raise NotFound(f"invalid name {name!r}")

    def _blob_dir(self, kind: ArtifactKind, version: str) -> Path:
        return self.root / "blobs" / kind.value / version

    def put(
        self, kind: ArtifactKind, name: str, files: Mapping[str, bytes], summary: ArtifactSummary
    ) -> VersionInfo:
        """Store a validated version (idempotent for identical content); returns its info."""
        if not NAME_RE.match(name):
            raise ArtifactInvalid(f"name {name!r} must match {NAME_RE.pattern}")
        version = artifact_digest(files)
        with self._blobs:
            self._put_locked(kind, name, version, files, summary)
        return self.get(kind, name, version)

    def _put_locked(
        self,
        kind: ArtifactKind,
        name: str,
        version: str,
        files: Mapping[str, bytes],
        summary: ArtifactSummary,
    ) -> None:
        target = self._blob_dir(kind, version)
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".{version}.", dir=target.parent))
            try:
                for f, data in files.items():
                    with open(tmp / f, "wb") as fh:
                        fh.write(data)
                        fh.flush()
                        os.fsync(fh.fileno())
                os.replace(tmp, target)
                dfd = os.open(target.parent, os.O_RDONLY)
                try:
                    os.fsync(dfd)
                finally:
                    os.close(dfd)
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
        size = sum(len(v) for v in files.values())
        with self._lock:
            self._db.execute(
                "INSERT OR IGNORE INTO versions VALUES (?, ?, ?, ?, ?, ?)",
                (kind.value, name, version, now_unix_ms(), size, json.dumps(summary.to_json())),
            )

    def _info(self, kind: ArtifactKind, row: tuple[str, str, int, int, str]) -> VersionInfo:
        name, version, created, size, summary = row
        aliases = tuple(
            a for (a,) in self._db.execute(
                "SELECT alias FROM aliases WHERE kind=? AND name=? AND version=? ORDER BY alias",
                (kind.value, name, version),
            )
        )  # fmt: skip
        return VersionInfo(kind, name, version, created, size, json.loads(summary), aliases)

    def get(self, kind: ArtifactKind, name: str, selector: str) -> VersionInfo:
        """A version by sha-256 or by alias; raises NotFound."""
        self._check_name(name)
        with self._lock:
            if VERSION_RE.match(selector):
                version = selector
            else:
                row = self._db.execute(
                    "SELECT version FROM aliases WHERE kind=? AND name=? AND alias=?",
                    (kind.value, name, selector),
                ).fetchone()
                if row is None:
                    raise NotFound(f"{kind.value} {name}@{selector} not found")
                version = row[0]
            found = self._db.execute(
                "SELECT name, version, created_unix_ms, size_bytes, summary FROM versions "
                "WHERE kind=? AND name=? AND version=?",
                (kind.value, name, version),
            ).fetchone()
            if found is None:
                raise NotFound(f"{kind.value} {name}@{selector} not found")
            return self._info(kind, found)

    def names(self, kind: ArtifactKind) -> list[str]:
        with self._lock:
            rows = self._db.execute(
                "SELECT DISTINCT name FROM versions WHERE kind=? ORDER BY name", (kind.value,)
            )
            return [r[0] for r in rows]

    def versions(self, kind: ArtifactKind, name: str) -> list[VersionInfo]:
        self._check_name(name)
        with self._lock:
            rows = self._db.execute(
                "SELECT name, version, created_unix_ms, size_bytes, summary FROM versions "
                "WHERE kind=? AND name=? ORDER BY created_unix_ms DESC, version",
                (kind.value, name),
            ).fetchall()
            return [self._info(kind, r) for r in rows]

    def read_file(self, kind: ArtifactKind, name: str, version: str, file: str) -> Path:
        info = self.get(kind, name, version)
        if file not in kind.files:
            raise NotFound(f"{kind.value} has no file {file!r}")
        return self._blob_dir(kind, info.version) / file

    def set_alias(self, kind: ArtifactKind, name: str, alias: str, version: str) -> VersionInfo:
        """Point ``alias`` at ``version`` in one transaction (readers see the old or the new)."""
        if not NAME_RE.match(alias) or VERSION_RE.match(alias):
            raise ArtifactInvalid(f"alias {alias!r} must match {NAME_RE.pattern} and not look like a version")
        check_aliasable(kind, self.get(kind, name, version).summary, alias)
        with self._lock:
            self._db.execute(
                "INSERT INTO aliases VALUES (?, ?, ?, ?, ?) ON CONFLICT (kind, name, alias) "
                "DO UPDATE SET version=excluded.version, updated_unix_ms=excluded.updated_unix_ms",
                (kind.value, name, alias, version, now_unix_ms()),
            )
        return self.get(kind, name, version)

    def delete_alias(self, kind: ArtifactKind, name: str, alias: str) -> None:
        self._check_name(name)
        with self._lock:
            cur = self._db.execute(
                "DELETE FROM aliases WHERE kind=? AND name=? AND alias=?", (kind.value, name, alias)
            )
            if cur.rowcount == 0:
                raise NotFound(f"{kind.value} {name}@{alias} not found")

    def delete_version(self, kind: ArtifactKind, name: str, version: str) -> None:
        info = self.get(kind, name, version)
        if info.aliases:
            raise Conflict(
                f"{kind.value} {name}@{version} is aliased as {list(info.aliases)}; move the aliases first"
            )
        with self._blobs:
            with self._lock:
                self._db.execute(
                    "DELETE FROM versions WHERE kind=? AND name=? AND version=?",
                    (kind.value, name, info.version),
                )
                still_used = self._db.execute(
                    "SELECT 1 FROM versions WHERE kind=? AND version=?", (kind.value, info.version)
                ).fetchone()
            if still_used is None:  # the same content may be registered under another name
                shutil.rmtree(self._blob_dir(kind, info.version), ignore_errors=True)
