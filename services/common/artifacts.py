"""Artifact references and content addresses, shared by the admin (which stores versions) and the
safeguard (which resolves and verifies them).

An artifact is a small set of named files: a checkpoint DB is ``checkpoint_db.json`` +
``checkpoint_db.safetensors`` (`rewind.templates`), a calibration is ``calibration.json``
(`rewind.conformal`). Its version is the sha-256 of the files, framed so that no two different
file sets hash alike:

    sha256( for name in sorted(files): name.utf8 || 0x00 || len(bytes) as u64 LE || bytes )

References on the wire: ``name@<64 hex>`` (a version), ``name@<alias>`` or ``name`` (=
``name@production``).
"""

from __future__ import annotations

import enum
import hashlib
import re
import struct
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from rewind.conformal import Calibration
from rewind.templates import CheckpointDB

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
VERSION_RE = re.compile(r"^[0-9a-f]{64}$")
DEFAULT_ALIAS = "production"


class ArtifactKind(enum.StrEnum):
    CHECKPOINT_DB = "checkpoint-dbs"
    CALIBRATION = "calibrations"

    @property
    def files(self) -> tuple[str, ...]:
        """The file names one version of this kind consists of."""
        if self is ArtifactKind.CHECKPOINT_DB:
            return ("checkpoint_db.json", "checkpoint_db.safetensors")
        return ("calibration.json",)


def artifact_digest(files: Mapping[str, bytes]) -> str:
    """The content address (module docstring) of a set of named files."""
    h = hashlib.sha256()
    for name in sorted(files):
        data = files[name]
        h.update(name.encode("utf-8"))
        h.update(b"\x00")
        h.update(struct.pack("<Q", len(data)))
        h.update(data)
    return h.hexdigest()


@dataclass(frozen=True, slots=True)
class ArtifactRef:
    """A parsed reference: exactly one of ``version`` (a sha-256) or ``alias`` is set."""

    name: str
    version: str | None = None
    alias: str | None = None

    def __post_init__(self) -> None:
        if not NAME_RE.match(self.name):
            raise ValueError(f"artifact name {self.name!r} must match {NAME_RE.pattern}")
        if (self.version is None) == (self.alias is None):
            raise ValueError("exactly one of version and alias must be set")
        if self.version is not None and not VERSION_RE.match(self.version):
            raise ValueError(f"version must be 64 lowercase hex characters, got {self.version!r}")
        if self.alias is not None and (not NAME_RE.match(self.alias) or VERSION_RE.match(self.alias)):
            raise ValueError(f"alias {self.alias!r} must match {NAME_RE.pattern} and not look like a version")

    @classmethod
    def parse(cls, text: str) -> ArtifactRef:
        """``name@<sha256>`` | ``name@<alias>`` | ``name`` (the production alias); raises ValueError."""
        name, sep, selector = text.partition("@")
        if not sep:
            return cls(name, alias=DEFAULT_ALIAS)
        if not selector:
            raise ValueError(f"reference {text!r} has an empty selector after '@'")
        if VERSION_RE.match(selector):
            return cls(name, version=selector)
        return cls(name, alias=selector)

    def __str__(self) -> str:
        return f"{self.name}@{self.version or self.alias}"


class ArtifactInvalid(Exception):
    """Bytes that do not verify or do not parse as the artifact kind."""


def parse_checkpoint_db(files: Mapping[str, bytes]) -> CheckpointDB:
    """Validate and load a checkpoint DB from its two files (raises ArtifactInvalid)."""
    with tempfile.TemporaryDirectory(prefix="rewind-db-") as tmp:
        for name in ArtifactKind.CHECKPOINT_DB.files:
            (Path(tmp) / name).write_bytes(files[name])
        try:
            return CheckpointDB.load(tmp)
        except (ValueError, KeyError, OSError) as exc:
            raise ArtifactInvalid(f"invalid checkpoint DB: {exc}") from exc
        except Exception as exc:  # safetensors raises its own error types on corrupt headers
            raise ArtifactInvalid(f"invalid checkpoint DB: {exc}") from exc


def parse_calibration(files: Mapping[str, bytes]) -> Calibration:
    try:
        return Calibration.from_json(files["calibration.json"].decode("utf-8"))
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise ArtifactInvalid(f"invalid calibration: {exc}") from exc
    except RecursionError:  # a deeply nested document (json has no depth limit of its own)
        raise ArtifactInvalid("invalid calibration: JSON nested too deeply") from None
