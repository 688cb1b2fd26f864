"""The admin HTTP API (FastAPI): artifact versions and aliases, server-side checkpoint-DB builds
as background jobs, the operator's view (live sessions, history, artifact pages:
`services.admin.views`), health, metrics, and its API docs served from local assets.

Thin: requests are parsed here, `publish` validates and stores, `BuildRunner` builds, the session
store is read.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Literal

from fastapi import Depends, FastAPI, File, Form, HTTPException, Request, Response, UploadFile
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, PlainTextResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from starlette.concurrency import run_in_threadpool

from rewind.conformal import Calibration, CalibrationMode
from rewind.detectors import Detector
from rewind.templates import TemplateMode
from services.admin.builds import BuildRejected, BuildRunner, BuildSpec, resolve_under_roots
from services.admin.calibrations import CalibrationRejected, CalibrationRequest, plan_calibration
from services.admin.catalog import Catalog, Conflict, NotFound, publish
from services.admin.jobs import LOST, JobStatus, JobStore
from services.admin.limits import FRAMING_BYTES, BodyGuard
from services.admin.metrics import CONTENT_TYPE, Metrics
from services.admin.settings import AdminSettings
from services.admin.views import create_views, meta_json
from services.common.artifacts import NAME_RE, VERSION_RE, ArtifactInvalid, ArtifactKind, parse_calibration
from services.safeguard.model import HistoryQuery, Label, StoredSession, TraceEntry, json_number
from services.safeguard.redis_store import RedisSessionStore
from services.safeguard.store import SessionNotFound, SessionStore, StoreUnavailable

log = logging.getLogger(__name__)
_STATIC = Path(__file__).with_name("static")
# Module level so FastAPI can resolve the annotation (postponed annotations cannot see closures).
_BEARER = HTTPBearer(auto_error=False, description="Bearer token (REWIND_ADMIN_AUTH_TOKEN)")
Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(_BEARER)]


class AliasBody(BaseModel):
    version: str = Field(pattern=r"^[0-9a-f]{64}$", description="sha-256 of the version to point at")


def _checked_alias(v: str | None) -> str | None:
    if v is not None and (not NAME_RE.match(v) or VERSION_RE.match(v)):
        raise ValueError(f"alias must match {NAME_RE.pattern} and not look like a version")
    return v


class BuildBody(BaseModel):
    """A server-side checkpoint-DB build. Paths are on the admin server, inside its build roots."""

    model_config = ConfigDict(extra="forbid")

    dataset: str = Field(max_length=4096, description="LeRobot v3 dataset directory of demonstrations")
    policy: str = Field(
        max_length=4096, description="policy checkpoint directory; the DB is pinned to its digest"
    )
    keyframes: Literal["heuristic", "manual"] = "heuristic"
    annotations: str | None = Field(
        default=None, max_length=4096, description="manual: a rewind.keyframes/1 JSON file"
    )
    slots: list[str] = Field(
        default=["grasped", "placed"], min_length=1, max_length=64, description="heuristic: slot names"
    )
    gripper_dim: int = Field(default=6, ge=0, description="heuristic: action index of the gripper")
    mode: Literal["kde", "mean"] = Field(default="kde", description="template rule (mean = ablation)")
    alias: str | None = Field(default=None, description="move this alias to the built version")

    @field_validator("slots")
    @classmethod
    def _slots(cls, v: list[str]) -> list[str]:
        if any(not s.strip() for s in v) or len(set(v)) != len(v):
            raise ValueError("slot names must be distinct and non-empty")
        return v

    @field_validator("alias")
    @classmethod
    def _alias(cls, v: str | None) -> str | None:
        return _checked_alias(v)

    @model_validator(mode="after")
    def _annotations(self) -> BuildBody:
        if (self.keyframes == "manual") != (self.annotations is not None):
            raise ValueError("annotations is required with keyframes=manual and not allowed otherwise")
        return self


class HistoryFilter(BaseModel):
    """Which completed sessions a calibration job considers (every given criterion must hold);
    their labels decide: successes calibrate, failures are reported, unlabelled ones left out."""

    model_config = ConfigDict(extra="forbid")

    robot_id: str | None = None
    policy_id: str | None = None
    calibration: str | None = Field(
        default=None, description="the pinned calibration's name or sha-256 version"
    )
    since_unix_ms: int | None = Field(default=None, ge=0)
    until_unix_ms: int | None = Field(default=None, ge=0)
    limit: int = Field(default=1000, ge=1, le=100_000, description="the most recently closed ones first")


class CalibrationBuildBody(BaseModel):
    """A calibration computed on the server from completed sessions labelled ``success``.

    Either ``mode`` + ``alpha`` (TIDE alone, as ``rewind calibrate --modes``; defaults pooled and
    0.001) or ``detectors`` + ``alpha_total`` (the detector suite, as ``rewind calibrate
    --detectors``; default 0.05). The statistic is the one the sessions computed (their pinned
    calibration's), so it is not a parameter.
    """

    model_config = ConfigDict(extra="forbid")

    sessions: list[str] | None = Field(
        default=None, min_length=1, max_length=100_000, description="completed session ids (the history's)"
    )
    filter: HistoryFilter | None = Field(default=None, description="instead of sessions")
    mode: Literal["pooled", "episode_max", "time_varying"] | None = None
    alpha: float | None = Field(default=None, gt=0, lt=1)
    detectors: list[Literal["tide", "progress", "change", "scene", "grip", "hold"]] | None = Field(
        default=None, min_length=1
    )
    alpha_total: float | None = Field(default=None, gt=0, lt=1)
    trim: int = Field(default=30, ge=0, description="steps dropped at both ends of each episode")
    change_from: int = Field(
        default=5, ge=0, description="detectors: the change, scene, grip and hold scores' first step"
    )
    scene_frame: Literal["world", "fixture", "objects"] | None = Field(
        default=None,
        description="with the scene detector (and only then): the frame the sessions' clients sent scenes in",
    )
    alias: str | None = Field(default=None, description="move this alias to the new version")

    @field_validator("alias")
    @classmethod
    def _alias(cls, v: str | None) -> str | None:
        return _checked_alias(v)

    @model_validator(mode="after")
    def _choice(self) -> CalibrationBuildBody:
        if (self.sessions is None) == (self.filter is None):
            raise ValueError("give exactly one of sessions (ids) and filter")
        if self.sessions is not None and len(set(self.sessions)) != len(self.sessions):
            raise ValueError("session ids must be distinct")
        if self.detectors is not None:
            if len(set(self.detectors)) != len(self.detectors):
                raise ValueError("detectors must be distinct")
            if self.mode is not None or self.alpha is not None:
                raise ValueError(
                    "detectors calibrate per-episode maxima under alpha_total: leave out mode and alpha"
                )
        elif self.alpha_total is not None:
            raise ValueError("alpha_total goes with detectors (a TIDE mode takes alpha)")
        scene = self.detectors is not None and "scene" in self.detectors
        if scene and self.scene_frame is None:
            raise ValueError(
                "the scene detector needs scene_frame: the frame the sessions' clients sent scenes in "
                "(world, fixture or objects)"
            )
        if not scene and self.scene_frame is not None:
            raise ValueError("scene_frame goes with the scene detector")
        return self

    def calibration_request(self) -> CalibrationRequest:
        if self.detectors is not None:
            return CalibrationRequest(
                trim=self.trim, detectors=tuple(Detector(d) for d in self.detectors),
                alpha_total=0.05 if self.alpha_total is None else self.alpha_total, change_from=self.change_from,
                scene_frame=self.scene_frame or "",
            )  # fmt: skip
        return CalibrationRequest(
            trim=self.trim,
            mode=CalibrationMode(self.mode or "pooled"),
            alpha=0.001 if self.alpha is None else self.alpha,
        )


def _session_json(rec: StoredSession) -> dict[str, object]:
    m, s = rec.meta, rec.summary
    return {
        **meta_json(m),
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
        "tide": [json_number(e.tide) for e in trace],
        "threshold": [json_number(e.threshold) for e in trace],
        "failing": [e.failing for e in trace],
        "detector": [e.detector for e in trace],
        "similarities": [[json_number(v) for v in e.similarities] for e in trace],
        "reason": [e.reason for e in trace],
    }


def create_app(settings: AdminSettings, *, session_store: SessionStore | None = None) -> FastAPI:
    """The admin app for ``settings``; ``session_store`` overrides ``settings.state_url``."""
    metrics = Metrics()
    token = settings.auth_token.get_secret_value() if settings.auth_token else None

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        catalog = Catalog(settings.data_dir)
        jobs = JobStore(settings.data_dir)
        lost = jobs.fail_unfinished(LOST)
        if lost:
            log.warning("marked %d unfinished job(s) from a previous run failed", lost)
        builds = BuildRunner(
            catalog, jobs, threads=settings.build_threads, max_pending=settings.max_pending_builds
        )
        store = session_store
        if store is None and settings.state_url:
            store = RedisSessionStore(
                settings.state_url, ttl_s=3600, trace_length=900, prefix=settings.redis_prefix
            )
        app.state.catalog = catalog
        app.state.jobs = jobs
        app.state.builds = builds
        app.state.store = store
        yield
        await run_in_threadpool(builds.close)  # a running build stops at its next episode
        jobs.fail_unfinished(LOST)
        jobs.close()
        catalog.close()
        if store is not None and session_store is None:
            await store.close()

    app = FastAPI(
        title="Rewind admin",
        version="1",
        description=(
            "Checkpoint DBs and calibrations as immutable sha-256 versions with aliases; the operator's view: "
            "live sessions (server-sent events), the history of completed sessions, labels, artifact details."
        ),
        lifespan=lifespan,
        docs_url=None,  # served below from the vendored assets: /docs works offline
        redoc_url=None,
    )
    app.mount("/static", StaticFiles(directory=_STATIC), name="static")

    # Auth and size are checked before the body is read (FastAPI parses a form before the
    # route's dependencies run); the checks in the routes below stay as the precise ones.
    app.add_middleware(BodyGuard, token=token, max_body_bytes=settings.max_upload_bytes + FRAMING_BYTES)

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

    def jobs(request: Request) -> JobStore:
        return request.app.state.jobs

    def require_builds() -> None:
        if not settings.build_roots:
            raise HTTPException(
                403,
                "server-side builds are disabled: set REWIND_ADMIN_BUILD_ROOTS to the directories they may read",
            )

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

    @app.exception_handler(BuildRejected)
    async def _rejected(_: Request, exc: BuildRejected) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, exc.status)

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
        counts = await run_in_threadpool(jobs(request).counts)
        for status in (JobStatus.QUEUED, JobStatus.RUNNING):
            gauges[f"rewind_admin_jobs_{status.value}"] = (f"Build jobs {status.value}.", counts[status])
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
                done = await s.list_history(HistoryQuery(limit=100_000))
                gauges["rewind_sessions_history"] = ("Completed sessions kept in the history.", len(done))
                gauges["rewind_sessions_history_labelled"] = (
                    "Completed sessions with a label.",
                    sum(r.label is not None for r in done),
                )
            except StoreUnavailable:
                gauges["rewind_session_store_up"] = ("Whether the session store answered.", 0)
        return PlainTextResponse(metrics.render(gauges), media_type=CONTENT_TYPE)

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} - API",
            swagger_js_url="/static/swagger-ui/swagger-ui-bundle.js",
            swagger_css_url="/static/swagger-ui/swagger-ui.css",
            swagger_favicon_url="/static/swagger-ui/favicon-32x32.png",
        )

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return get_redoc_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} - ReDoc",
            redoc_js_url="/static/redoc/redoc.standalone.js",
            redoc_favicon_url="/static/swagger-ui/favicon-32x32.png",
            with_google_fonts=False,
        )

    # History, the live stream, artifact details and the pages (before /v1/sessions/{id} and
    # /v1/{kind}, which would match /v1/sessions/history and /v1/sessions/stream).
    app.include_router(
        create_views(store=store, catalog=catalog, session_json=_session_json, read=Read, write=Write)
    )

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
            return publish(
                cat,
                kind,
                name,
                blobs,
                expect_policy_digest=expect_policy_digest,
                expect_feature_dim=expect_feature_dim,
                alias=alias,
            ).to_json()

        return await run_in_threadpool(work)

    # --- server-side builds and jobs (before /v1/{kind}, which would match /v1/jobs) ---------
    @app.post(
        "/v1/checkpoint-dbs/{name}/builds",
        status_code=202,
        tags=["jobs"],
        dependencies=[Write, Depends(require_builds)],
    )
    async def build(request: Request, name: str, body: BuildBody) -> JSONResponse:
        """Build a checkpoint DB on the server as a background job (dataset -> keyframes -> policy
        features -> templates), stored like an upload. Answers 202 with the job; poll ``Location``."""
        if not NAME_RE.match(name):
            raise HTTPException(422, f"name {name!r} must match {NAME_RE.pattern}")
        roots = settings.build_roots

        def work() -> dict[str, object]:
            spec = BuildSpec(
                dataset=resolve_under_roots(body.dataset, roots, what="dataset", is_dir=True),
                policy=resolve_under_roots(body.policy, roots, what="policy", is_dir=True),
                keyframes=body.keyframes,
                annotations=None
                if body.annotations is None
                else resolve_under_roots(body.annotations, roots, what="annotations", is_dir=False),
                slot_names=tuple(body.slots),
                gripper_dim=body.gripper_dim,
                mode=TemplateMode(body.mode),
            )
            builds: BuildRunner = request.app.state.builds
            return builds.submit(name, spec, body.alias).to_json()

        job = await run_in_threadpool(work)  # path checks touch the filesystem
        return JSONResponse(job, 202, headers={"Location": f"/v1/jobs/{job['id']}"})

    @app.post("/v1/calibrations/{name}/builds", status_code=202, tags=["jobs"], dependencies=[Write])
    async def calibration_build(request: Request, name: str, body: CalibrationBuildBody) -> JSONResponse:
        """Calibrate ``name`` on the server from completed sessions labelled ``success`` (by id or
        by filter), as a background job; the result is a new version, stored like an upload.
        Refused (4xx, no job) when the sessions cannot give a valid threshold. Answers 202 with
        the job; poll ``Location``."""
        if not NAME_RE.match(name):
            raise HTTPException(422, f"name {name!r} must match {NAME_RE.pattern}")
        s = store(request)
        req = body.calibration_request()
        try:
            if body.sessions is not None:
                records, unknown = [], []
                for sid in body.sessions:
                    try:
                        records.append(await s.history(sid))
                    except SessionNotFound:
                        unknown.append(sid)
                if unknown:
                    raise HTTPException(
                        422,
                        f"no completed session {unknown[:10]} in the history (live, expired or never opened)",
                    )
            else:
                f = body.filter
                assert f is not None
                # Every outcome: the labels decide (successes calibrate, failures are reported).
                query = HistoryQuery(
                    robot_id=f.robot_id,
                    policy_id=f.policy_id,
                    calibration=f.calibration,
                    since_unix_ms=f.since_unix_ms,
                    until_unix_ms=f.until_unix_ms,
                    limit=f.limit,
                )
                records = await s.list_history(query)
                if not records:
                    raise HTTPException(422, "the filter matches no completed session in the history")
        except StoreUnavailable as exc:
            raise HTTPException(503, f"session store unavailable: {exc}") from None
        cat = catalog(request)

        def pinned_calibrations() -> dict[str, Calibration]:
            out: dict[str, Calibration] = {}
            for r in records:
                pin = r.meta.calibration
                if r.label is not Label.SUCCESS or pin.version in out:
                    continue
                try:
                    path = cat.read_file(ArtifactKind.CALIBRATION, pin.name, pin.version, "calibration.json")
                    out[pin.version] = parse_calibration({"calibration.json": path.read_bytes()})
                except (NotFound, OSError):
                    raise CalibrationRejected(
                        422,
                        f"session {r.meta.session_id} pinned calibration {pin.name}@{pin.version}, which this "
                        "admin does not hold: push that file (rewind push calibration) so the job knows the "
                        "statistic the session computed",
                    ) from None
            return out

        pinned = await run_in_threadpool(pinned_calibrations)
        plan = plan_calibration(req, records, pinned, explicit=body.sessions is not None)
        loop = asyncio.get_running_loop()

        def read_trace(session_id: str) -> list[TraceEntry]:
            # From the build worker: the store's client lives on this event loop.
            return asyncio.run_coroutine_threadsafe(s.history_trace(session_id), loop).result(timeout=120)

        builds: BuildRunner = request.app.state.builds
        job = await run_in_threadpool(
            lambda: builds.submit_calibration(name, plan, body.alias, read_trace).to_json()
        )
        return JSONResponse(job, 202, headers={"Location": f"/v1/jobs/{job['id']}"})

    @app.get("/v1/jobs", tags=["jobs"], dependencies=[Read])
    def list_jobs(request: Request, limit: int = 100) -> dict[str, list[dict[str, object]]]:
        """Most recent first."""
        return {"jobs": [j.to_json() for j in jobs(request).list(max(1, min(limit, 1000)))]}

    @app.get("/v1/jobs/{job_id}", tags=["jobs"], dependencies=[Read])
    def get_job(request: Request, job_id: str) -> dict[str, object]:
        """Status (queued | running | succeeded | failed), stage, progress, message, version."""
        return jobs(request).get(job_id).to_json()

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

    return app
