"""The admin HTTP API (FastAPI): artifact versions and aliases, the sessions view, health, metrics.

Thin: requests are parsed here, `Catalog` stores, `validate` checks, the session store is read.
"""

from __future__ import annotations

import hmac
import logging
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated

from fastapi import Depends, FastAPI, File, Form, HTTPException, Request, Response, UploadFile
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, PlainTextResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from services.admin.catalog import Catalog, Conflict, NotFound, validate
from services.admin.metrics import Metrics
from services.admin.settings import AdminSettings
from services.common.artifacts import ArtifactInvalid, ArtifactKind
from services.safeguard.model import StoredSession, TraceEntry
from services.safeguard.redis_store import RedisSessionStore
from services.safeguard.store import SessionNotFound, SessionStore, StoreUnavailable

log = logging.getLogger(__name__)
_VIEW = Path(__file__).with_name("sessions.html")
# Module level so FastAPI can resolve the annotation (postponed annotations cannot see closures).
_BEARER = HTTPBearer(auto_error=False, description="Bearer token (REWIND_ADMIN_AUTH_TOKEN)")
Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(_BEARER)]


class AliasBody(BaseModel):
    version: str = Field(pattern=r"^[0-9a-f]{64}$", description="sha-256 of the version to point at")


def _num(x: float) -> float | str | None:
    if math.isnan(x):
        return None
    return x if math.isfinite(x) else ("inf" if x > 0 else "-inf")


def _session_json(rec: StoredSession) -> dict[str, object]:
    m, s = rec.meta, rec.summary
    return {
        "session_id": m.session_id,
        "robot_id": m.robot_id,
        "policy_id": m.policy_id,
        "policy_digest": m.policy_digest,
        "checkpoint_db": {"name": m.checkpoint_db.name, "version": m.checkpoint_db.version},
        "calibration": {"name": m.calibration.name, "version": m.calibration.version},
        "mode": m.mode.name,
        "epoch": rec.epoch,
        "version": rec.version,
        "summary": {
            "steps": s.steps, "alarms": s.alarms, "respawns": s.respawns, "holds": s.holds, "max_tide": s.max_tide,
        },
        "created_unix_ms": m.created_unix_ms,
        "updated_unix_ms": rec.updated_unix_ms,
    }  # fmt: skip


def _trace_json(trace: list[TraceEntry]) -> dict[str, list[object]]:
    return {
        "step_index": [e.step_index for e in trace],
        "kind": [e.kind.name for e in trace],
        "tide": [_num(e.tide) for e in trace],
        "threshold": [_num(e.threshold) for e in trace],
        "failing": [e.failing for e in trace],
        "similarities": [[_num(v) for v in e.similarities] for e in trace],
        "reason": [e.reason for e in trace],
    }


def create_app(settings: AdminSettings, *, session_store: SessionStore | None = None) -> FastAPI:
    """The admin app for ``settings``; ``session_store`` overrides ``settings.state_url``."""
    metrics = Metrics()
    token = settings.auth_token.get_secret_value() if settings.auth_token else None

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        catalog = Catalog(settings.data_dir)
        store = session_store
        if store is None and settings.state_url:
            store = RedisSessionStore(
                settings.state_url, ttl_s=3600, trace_length=900, prefix=settings.redis_prefix
            )
        app.state.catalog = catalog
        app.state.store = store
        yield
        catalog.close()
        if store is not None and session_store is None:
            await store.close()

    app = FastAPI(
        title="Rewind admin",
        version="1",
        description="Checkpoint DBs and calibrations as immutable sha-256 versions with aliases; sessions view.",
        lifespan=lifespan,
    )

    def _authorized(creds: HTTPAuthorizationCredentials | None) -> None:
        if token is None:
            return
        if creds is None or not hmac.compare_digest(creds.credentials.encode(), token.encode()):
            raise HTTPException(
                401, "missing or invalid bearer token", headers={"WWW-Authenticate": "Bearer"}
            )

    def require_write(creds: Credentials) -> None:
        _authorized(creds)

    def require_read(creds: Credentials) -> None:
        if settings.auth_reads:
            _authorized(creds)

    Write = Depends(require_write)
    Read = Depends(require_read)

    def catalog(request: Request) -> Catalog:
        return request.app.state.catalog

    def store(request: Request) -> SessionStore:
        s = request.app.state.store
        if s is None:
            raise HTTPException(503, "no session store configured (REWIND_ADMIN_STATE_URL)")
        return s

    @app.middleware("http")
    async def observe(request: Request, call_next: Callable[[Request], Awaitable[Response]]) -> Response:
        t0 = time.perf_counter()
        response = await call_next(request)
        route = request.scope.get("route")
        path = getattr(route, "path", "unmatched")
        metrics.observe_request(path, request.method, response.status_code, time.perf_counter() - t0)
        return response

    @app.exception_handler(NotFound)
    async def _nf(_: Request, exc: NotFound) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, 404)

    @app.exception_handler(Conflict)
    async def _conflict(_: Request, exc: Conflict) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, 409)

    @app.exception_handler(ArtifactInvalid)
    async def _invalid(_: Request, exc: ArtifactInvalid) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, 422)

    # --- health ---------------------------------------------------------------------------
    @app.get("/healthz", tags=["health"])
    def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/readyz", tags=["health"])
    async def readyz(request: Request) -> JSONResponse:
        checks: dict[str, str] = {}
        try:
            await run_in_threadpool(catalog(request).ping)
            checks["catalog"] = "ok"
        except Exception as exc:
            checks["catalog"] = f"error: {exc}"
        s = request.app.state.store
        if s is not None:
            try:
                await s.ping()
                checks["session_store"] = "ok"
            except StoreUnavailable as exc:
                checks["session_store"] = f"error: {exc}"
        ok = all(v == "ok" for v in checks.values())
        return JSONResponse({"ready": ok, "checks": checks}, 200 if ok else 503)

    @app.get("/metrics", tags=["health"], response_class=PlainTextResponse)
    async def prometheus(request: Request) -> PlainTextResponse:
        gauges: dict[str, tuple[str, float]] = {}
        s = request.app.state.store
        if s is not None:
            try:
                sessions = await s.list_sessions(limit=10_000)
                total = {"steps": 0, "alarms": 0, "respawns": 0, "holds": 0}
                for rec in sessions:
                    for k in total:
                        total[k] += getattr(rec.summary, k)
                gauges["rewind_sessions_live"] = ("Live safeguard sessions.", len(sessions))
                for k, v in total.items():
                    gauges[f"rewind_session_{k}"] = (f"Sum of {k} over live sessions.", v)
            except StoreUnavailable:
                gauges["rewind_session_store_up"] = ("Whether the session store answered.", 0)
        return PlainTextResponse(metrics.render(gauges), media_type="text/plain; version=0.0.4")

    # --- sessions view (before /v1/{kind}, which would match /v1/sessions) ------------------------------------------------------------------------
    @app.get("/v1/sessions", tags=["sessions"], dependencies=[Read])
    async def list_sessions(request: Request, limit: int = 100) -> dict[str, list[dict[str, object]]]:
        try:
            recs = await store(request).list_sessions(limit=max(1, min(limit, 1000)))
        except StoreUnavailable as exc:
            raise HTTPException(503, f"session store unavailable: {exc}") from None
        return {"sessions": [_session_json(r) for r in recs]}

    @app.get("/v1/sessions/{session_id}", tags=["sessions"], dependencies=[Read])
    async def get_session(request: Request, session_id: str, limit: int = 900) -> dict[str, object]:
        """Session record plus its trace: TIDE, threshold, slot similarities and decisions per step."""
        s = store(request)
        try:
            rec = await s.load(session_id)
            trace = await s.trace(session_id, limit=max(1, min(limit, 10_000)))
        except SessionNotFound:
            raise HTTPException(404, f"no session {session_id!r}") from None
        except StoreUnavailable as exc:
            raise HTTPException(503, f"session store unavailable: {exc}") from None
        return {**_session_json(rec), "trace": _trace_json(trace)}

    # --- artifacts --------------------------------------------------------------------------
    @app.post("/v1/{kind}/{name}/versions", status_code=201, tags=["artifacts"], dependencies=[Write])
    async def upload(
        request: Request,
        kind: ArtifactKind,
        name: str,
        files: Annotated[list[UploadFile], File(description="the kind's files, by their file names")],
        expect_policy_digest: Annotated[str | None, Form()] = None,
        expect_feature_dim: Annotated[int | None, Form()] = None,
        alias: Annotated[str | None, Form(description="move this alias to the new version")] = None,
    ) -> dict[str, object]:
        """Upload one version (multipart). Validated before it becomes visible; identical content is idempotent."""
        blobs: dict[str, bytes] = {}
        total = 0
        for f in files:
            data = await f.read(settings.max_upload_bytes + 1 - total)
            total += len(data)
            if total > settings.max_upload_bytes:
                raise HTTPException(413, f"upload exceeds {settings.max_upload_bytes} bytes")
            if not f.filename or f.filename in blobs:
                raise HTTPException(422, f"file names must be given and distinct, got {f.filename!r}")
            blobs[f.filename] = data
        cat = catalog(request)

        def work() -> dict[str, object]:
            summary = validate(
                kind, blobs, expect_policy_digest=expect_policy_digest, expect_feature_dim=expect_feature_dim
            )
            info = cat.put(kind, name, blobs, summary)
            if alias:
                info = cat.set_alias(kind, name, alias, info.version)
            return info.to_json()

        return await run_in_threadpool(work)

    @app.get("/v1/{kind}", tags=["artifacts"], dependencies=[Read])
    def list_names(request: Request, kind: ArtifactKind) -> dict[str, list[str]]:
        return {"names": catalog(request).names(kind)}

    @app.get("/v1/{kind}/{name}/versions", tags=["artifacts"], dependencies=[Read])
    def list_versions(request: Request, kind: ArtifactKind, name: str) -> dict[str, list[dict[str, object]]]:
        return {"versions": [v.to_json() for v in catalog(request).versions(kind, name)]}

    @app.get("/v1/{kind}/{name}/versions/{selector}", tags=["artifacts"], dependencies=[Read])
    def get_version(request: Request, kind: ArtifactKind, name: str, selector: str) -> dict[str, object]:
        """A version by sha-256 or alias (e.g. ``production``)."""
        return catalog(request).get(kind, name, selector).to_json()

    @app.get("/v1/{kind}/{name}/versions/{version}/files/{file}", tags=["artifacts"], dependencies=[Read])
    def download(request: Request, kind: ArtifactKind, name: str, version: str, file: str) -> FileResponse:
        path = catalog(request).read_file(kind, name, version, file)
        return FileResponse(path, media_type="application/octet-stream", filename=file)

    @app.delete(
        "/v1/{kind}/{name}/versions/{version}", status_code=204, tags=["artifacts"], dependencies=[Write]
    )
    def delete_version(request: Request, kind: ArtifactKind, name: str, version: str) -> Response:
        """Refused (409) while an alias points at the version."""
        catalog(request).delete_version(kind, name, version)
        return Response(status_code=204)

    @app.put("/v1/{kind}/{name}/aliases/{alias}", tags=["artifacts"], dependencies=[Write])
    def set_alias(
        request: Request, kind: ArtifactKind, name: str, alias: str, body: AliasBody
    ) -> dict[str, object]:
        """Move an alias atomically."""
        return catalog(request).set_alias(kind, name, alias, body.version).to_json()

    @app.delete(
        "/v1/{kind}/{name}/aliases/{alias}", status_code=204, tags=["artifacts"], dependencies=[Write]
    )
    def delete_alias(request: Request, kind: ArtifactKind, name: str, alias: str) -> Response:
        catalog(request).delete_alias(kind, name, alias)
        return Response(status_code=204)

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def view() -> HTMLResponse:
        return HTMLResponse(_VIEW.read_text(encoding="utf-8"))

    return app
