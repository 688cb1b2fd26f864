"""Resolve checkpoint-DB and calibration references to pinned versions and load them.

Sources, in order: the admin service (``admin_url``), else a local directory (``artifacts_dir``,
see `SafeguardSettings`). Every byte is verified against its content address before use, and
loaded artifacts are cached by version (sha-256) in memory and, with ``cache_dir``, on disk, so
a version is fetched once however many sessions pin it.
"""

from __future__ import annotations

import asyncio
import os
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TypeVar

import httpx

from rewind.conformal import Calibration
from rewind.templates import CheckpointDB
from services.common.artifacts import (
    DEFAULT_ALIAS,
    ArtifactInvalid,
    ArtifactKind,
    ArtifactRef,
    artifact_digest,
    parse_calibration,
    parse_checkpoint_db,
)
from services.safeguard.model import ArtifactPin

_A = TypeVar("_A", CheckpointDB, Calibration)


class ArtifactError(Exception):
    """Base class; subclasses say which status a caller should answer."""


class ArtifactNotFound(ArtifactError):
    pass


class ArtifactUnavailable(ArtifactError):
    """The admin service could not be reached."""


class ArtifactResolver:
    def __init__(
        self,
        *,
        admin_url: str | None,
        admin_token: str | None,
        artifacts_dir: Path | None,
        cache_dir: Path | None,
        timeout_s: float = 10.0,
    ) -> None:
        self._dir = artifacts_dir
        self._cache_dir = cache_dir
        headers = {"authorization": f"Bearer {admin_token}"} if admin_token else {}
        self._http = (
            httpx.AsyncClient(base_url=admin_url, headers=headers, timeout=timeout_s) if admin_url else None
        )
        self._dbs: dict[str, CheckpointDB] = {}
        self._cals: dict[str, Calibration] = {}
        self._lock = asyncio.Lock()

    async def close(self) -> None:
        if self._http is not None:
            await self._http.aclose()

    # --- resolution -----------------------------------------------------------------------
    async def resolve(self, kind: ArtifactKind, requested: str) -> ArtifactPin:
        """``name@sha`` / ``name@alias`` / ``name`` -> the pinned version (raises ValueError on syntax)."""
        ref = ArtifactRef.parse(requested)
        if self._http is not None:
            try:
                return await self._resolve_admin(kind, ref, requested)
            except ArtifactNotFound:
                if self._dir is None:
                    raise
        return self._resolve_local(kind, ref, requested)

    async def _resolve_admin(self, kind: ArtifactKind, ref: ArtifactRef, requested: str) -> ArtifactPin:
        assert self._http is not None
        selector = ref.version or ref.alias
        try:
            r = await self._http.get(f"/v1/{kind.value}/{ref.name}/versions/{selector}")
        except httpx.HTTPError as exc:
            raise ArtifactUnavailable(f"admin service unreachable: {exc}") from exc
        if r.status_code == 404:
            raise ArtifactNotFound(f"{kind.value} {ref} not found")
        if r.status_code != 200:
            raise ArtifactUnavailable(f"admin service answered {r.status_code} for {kind.value} {ref}")
        version = r.json().get("version")
        if not isinstance(version, str) or (ref.version is not None and version != ref.version):
            raise ArtifactInvalid(f"admin service returned an unexpected version for {ref}")
        return ArtifactPin(ref.name, version, requested)

    def _local_files(self, kind: ArtifactKind, name: str) -> dict[str, bytes]:
        assert self._dir is not None
        root = self._dir / kind.value / name
        try:
            return {f: (root / f).read_bytes() for f in kind.files}
        except FileNotFoundError:
            raise ArtifactNotFound(f"{kind.value} {name!r} not found in {self._dir}") from None

    def _resolve_local(self, kind: ArtifactKind, ref: ArtifactRef, requested: str) -> ArtifactPin:
        if self._dir is None:
            raise ArtifactNotFound(f"{kind.value} {ref}: no admin service or artifacts directory configured")
        files = self._local_files(kind, ref.name)
        digest = artifact_digest(files)
        if ref.alias is not None and ref.alias != DEFAULT_ALIAS:
            raise ArtifactNotFound(
                f"{kind.value} {ref}: a local directory has only the {DEFAULT_ALIAS} alias"
            )
        if ref.version is not None and ref.version != digest:
            raise ArtifactNotFound(f"{kind.value} {ref}: the local version is {digest}")
        return ArtifactPin(ref.name, digest, requested)

    # --- loading ----------------------------------------------------------------------------
    async def _files(self, kind: ArtifactKind, pin: ArtifactPin) -> dict[str, bytes]:
        cached = self._read_cache(kind, pin.version)
        if cached is not None:
            return cached
        files: dict[str, bytes] | None = None
        if self._http is not None:
            try:
                files = await self._fetch_admin(kind, pin)
            except ArtifactNotFound:
                if self._dir is None:
                    raise
        if files is None:
            files = self._local_files(kind, pin.name)
        if artifact_digest(files) != pin.version:
            raise ArtifactInvalid(
                f"{kind.value} {pin.name}@{pin.version}: content does not match its version"
            )
        self._write_cache(kind, pin.version, files)
        return files

    async def _fetch_admin(self, kind: ArtifactKind, pin: ArtifactPin) -> dict[str, bytes]:
        assert self._http is not None
        out: dict[str, bytes] = {}
        for f in kind.files:
            try:
                r = await self._http.get(f"/v1/{kind.value}/{pin.name}/versions/{pin.version}/files/{f}")
            except httpx.HTTPError as exc:
                raise ArtifactUnavailable(f"admin service unreachable: {exc}") from exc
            if r.status_code == 404:
                raise ArtifactNotFound(f"{kind.value} {pin.name}@{pin.version} not found")
            if r.status_code != 200:
                raise ArtifactUnavailable(f"admin service answered {r.status_code}")
            out[f] = r.content
        return out

    def _read_cache(self, kind: ArtifactKind, version: str) -> dict[str, bytes] | None:
        if self._cache_dir is None:
            return None
        root = self._cache_dir / kind.value / version
        try:
            files = {f: (root / f).read_bytes() for f in kind.files}
        except FileNotFoundError:
            return None
        # A cache entry is trusted only if it still hashes to its name.
        return files if artifact_digest(files) == version else None

    def _write_cache(self, kind: ArtifactKind, version: str, files: Mapping[str, bytes]) -> None:
        if self._cache_dir is None:
            return
        root = self._cache_dir / kind.value / version
        if root.exists():
            return
        root.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{version}.", dir=root.parent))
        for name, data in files.items():
            with open(tmp / name, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
        try:
            os.replace(tmp, root)
        except OSError:  # another writer won the race: its copy is identical
            for name in files:
                (tmp / name).unlink(missing_ok=True)
            tmp.rmdir()

    async def _parsed(
        self,
        kind: ArtifactKind,
        pin: ArtifactPin,
        cache: dict[str, _A],
        parse: Callable[[Mapping[str, bytes]], _A],
    ) -> _A:
        """The parsed artifact of a pinned version, fetched and parsed once per process."""
        found = cache.get(pin.version)
        if found is not None:
            return found
        async with self._lock:
            parsed = parse(await self._files(kind, pin))
            cache[pin.version] = parsed
            return parsed

    async def checkpoint_db(self, pin: ArtifactPin) -> CheckpointDB:
        return await self._parsed(ArtifactKind.CHECKPOINT_DB, pin, self._dbs, parse_checkpoint_db)

    async def calibration(self, pin: ArtifactPin) -> Calibration:
        return await self._parsed(ArtifactKind.CALIBRATION, pin, self._cals, parse_calibration)
