"""The operator's view over HTTP: the live stream of sessions (server-sent events), the history of
completed sessions (listing, filters, episode traces, CSV/Parquet download, labels), artifact
details for their pages, and the HTML pages themselves.

Thin like the rest of the admin: the session store answers, `Catalog` holds the artifacts; this
module only shapes what they return for a person and a browser.
"""

from __future__ import annotations

import asyncio
import csv
import io
import json
import math
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path
from typing import Annotated, Literal, TypeVar

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request, Response, params
from fastapi.responses import HTMLResponse, StreamingResponse
from pydantic import BaseModel, ConfigDict
from starlette.concurrency import run_in_threadpool

from rewind.templates import CheckpointDB
from services.admin.catalog import Catalog
from services.common.artifacts import ArtifactKind, parse_calibration, parse_checkpoint_db
from services.safeguard.model import (
    HistoryQuery,
    HistoryRecord,
    Label,
    SessionMeta,
    StoredSession,
    TraceEntry,
    event_fields,
    json_number,
)
from services.safeguard.store import SessionNotFound, SessionStore, StoreUnavailable

PAGES = Path(__file__).with_name("pages")
# The live stream: how often it looks at the store, and how long one response lasts before the
# page reconnects (a bounded response never keeps a shutting-down server waiting for long).
STREAM_TICK_S = 0.5
STREAM_MAX_S = 60.0
# Steps read for a history episode or the first message of a live stream.
FULL_TRACE = 100_000

Outcome = Literal["success", "failure", "unlabelled"]
_T = TypeVar("_T")


class LabelBody(BaseModel):
    model_config = ConfigDict(extra="forbid")

    label: Label


def trace_columns(trace: list[TraceEntry], control_hz: float) -> dict[str, list[object]]:
    """The trace column-wise, with the episode time ``t_s`` = step / control rate."""
    return {
        "step_index": [e.step_index for e in trace],
        "t_s": [e.step_index / control_hz for e in trace],
        "unix_ms": [e.unix_ms for e in trace],
        "kind": [e.kind.name for e in trace],
        "tide": [json_number(e.tide) for e in trace],
        "threshold": [json_number(e.threshold) for e in trace],
        "failing": [e.failing for e in trace],
        "detector": [e.detector for e in trace],
        "progress_s": [json_number(e.progress_s) for e in trace],
        "change_score": [json_number(e.change) for e in trace],
        "grip_score": [json_number(e.grip) for e in trace],
        "hold_score": [json_number(e.hold) for e in trace],
        "scene_score": [json_number(e.scene) for e in trace],
        "similarities": [[json_number(v) for v in e.similarities] for e in trace],
        "respawn_slot": [e.respawn_slot for e in trace],
        "respawn_slot_name": [e.respawn_slot_name for e in trace],
        "respawn_steps": [e.respawn_steps for e in trace],
        "rung": [e.rung for e in trace],
        "event": [e.event for e in trace],
        "reason": [e.reason for e in trace],
    }


def detectors_json(meta: SessionMeta) -> dict[str, float | str | None]:
    """Detector name -> the calibrated threshold the session alarms at."""
    return {name: json_number(thr) for name, thr in meta.detectors}


def events(trace: list[TraceEntry], session_id: str) -> list[dict[str, object]]:
    return [event_fields(e, session_id) for e in trace if e.event]


def meta_json(m: SessionMeta) -> dict[str, object]:
    """What a session pins, as the live list and the history show it."""
    return {
        "session_id": m.session_id,
        "robot_id": m.robot_id,
        "policy_id": m.policy_id,
        "policy_digest": m.policy_digest,
        "checkpoint_db": {"name": m.checkpoint_db.name, "version": m.checkpoint_db.version},
        "calibration": {"name": m.calibration.name, "version": m.calibration.version},
        "mode": m.mode.name,
    }


def history_json(rec: HistoryRecord) -> dict[str, object]:
    m, s = rec.meta, rec.summary
    return {
        **meta_json(m),
        "epoch": rec.epoch,
        "slot_names": list(m.slot_names),
        "detectors": detectors_json(m),
        "control_hz": m.control_hz,
        "summary": {
            "steps": s.steps, "alarms": s.alarms, "respawns": s.respawns, "holds": s.holds,
            "max_tide": json_number(s.max_tide),
        },
        "created_unix_ms": m.created_unix_ms,
        "closed_unix_ms": rec.closed_unix_ms,
        "label": None if rec.label is None else rec.label.value,
        "labelled_unix_ms": rec.labelled_unix_ms or None,
        "outcome": rec.outcome,
    }  # fmt: skip


# Flat CSV/Parquet columns: one row per step, slot similarities as sim_<slot name>.
_FLAT = (
    "step_index", "t_s", "unix_ms", "kind", "tide", "threshold", "failing", "detector", "progress_s",
    "change_score", "grip_score", "hold_score", "scene_score", "respawn_slot", "respawn_slot_name",
    "respawn_steps", "rung", "event", "reason",
)  # fmt: skip


def _flat_rows(trace: list[TraceEntry], slot_names: list[str], control_hz: float) -> dict[str, list[object]]:
    cols = trace_columns(trace, control_hz)
    out: dict[str, list[object]] = {k: cols[k] for k in _FLAT}
    n = max((len(e.similarities) for e in trace), default=0)
    names = [slot_names[k] if k < len(slot_names) else f"slot{k}" for k in range(n)]
    for k, name in enumerate(names):
        out[f"sim_{name}"] = [e.similarities[k] if k < len(e.similarities) else math.nan for e in trace]
    for col, attr in (
        ("tide", "tide"),
        ("threshold", "threshold"),
        ("progress_s", "progress_s"),
        ("change_score", "change"),
        ("grip_score", "grip"),
        ("hold_score", "hold"),
        ("scene_score", "scene"),
    ):
        out[col] = [getattr(e, attr) for e in trace]  # numbers, not their JSON spelling
    return out


def trace_csv(trace: list[TraceEntry], slot_names: list[str], control_hz: float) -> str:
    cols = _flat_rows(trace, slot_names, control_hz)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for row in zip(*cols.values(), strict=True):
        w.writerow(["" if isinstance(v, float) and math.isnan(v) else v for v in row])
    return buf.getvalue()


def trace_parquet(trace: list[TraceEntry], slot_names: list[str], control_hz: float) -> bytes:
    """Parquet bytes; raises ImportError without pyarrow (the ``sim`` extra)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table(_flat_rows(trace, slot_names, control_hz))
    buf = io.BytesIO()
    pq.write_table(table, buf)
    return buf.getvalue()


def calibration_details(files: dict[str, bytes]) -> dict[str, object]:
    """What a calibration's page shows, from its file: per detector its threshold, alpha, n and
    the scores it was taken over where the file records them (empty for older files)."""
    cal = parse_calibration(files)
    suite = cal.detectors
    detectors: list[dict[str, object]] = []
    if suite is None:
        detectors.append(
            {
                "detector": "tide", "threshold": json_number(cal.threshold), "alpha": cal.alpha,
                "n_scores": cal.n_scores, "scores": list(cal.scores),
            }
        )  # fmt: skip
    else:
        for e in suite.entries:
            detectors.append(
                {
                    "detector": e.detector.value, "threshold": json_number(e.threshold), "alpha": e.alpha,
                    "alpha_effective": e.alpha_effective, "n_scores": e.n_scores, "scores": list(e.scores),
                }
            )  # fmt: skip
    doc = json.loads(files["calibration.json"])
    return {
        "mode": cal.mode.value,
        "alpha": cal.alpha,
        "n_scores": cal.n_scores,
        "threshold": json_number(cal.threshold),
        "trim": cal.trim,
        "chunk_size": cal.chunk_size,
        "action_dim": cal.action_dim,
        "policy_digest": cal.policy_digest,
        "source_episodes": list(cal.source_episodes),
        "statistic": doc.get("statistic"),
        "detectors": detectors,
        "suite": None if suite is None else {k: v for k, v in suite.to_dict().items() if k != "entries"},
        "band": None
        if cal.band_mean is None or cal.band_scale is None
        else {
            "mean": [json_number(float(x)) for x in cal.band_mean],
            "upper": [json_number(cal.threshold_at(i)) for i in range(cal.band_mean.size)],
        },
    }


def db_details(files: dict[str, bytes]) -> dict[str, object]:
    """What a checkpoint DB's page shows: its slots, how each was built and which episode was
    chosen, the gates, and the cosine similarity between its templates (how distinct the slots
    are). Per-episode similarity curves are not part of the DB's files."""
    db: CheckpointDB = parse_checkpoint_db(files)
    cross = (db.templates.astype(np.float64) @ db.templates.T.astype(np.float64)).tolist()
    params = db.params
    slots = []
    for k, name in enumerate(db.slot_names):
        built = params.slots[k] if params.slots else None
        slots.append(
            {
                "index": k,
                "name": name,
                "gate": None if db.gates is None else json_number(float(db.gates[k])),
                "chosen_episode": None if built is None else built.chosen_episode,
                "pca_dims": None if built is None else built.pca_dims,
                "bandwidth": None if built is None else json_number(float(built.bandwidth)),
            }
        )
    return {
        "slot_names": list(db.slot_names),
        "n_slots": db.n_slots,
        "feature_dim": db.feature_dim,
        "policy_digest": db.policy_digest,
        "source_episodes": list(db.source_episodes),
        "dropped_episodes": list(params.dropped_episodes),
        "mode": params.mode.value,
        "slots": slots,
        "template_similarity": [[json_number(float(v)) for v in row] for row in cross],
    }


def _sse(event: str, data: object) -> bytes:
    return f"event: {event}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n".encode()


def create_views(
    *,
    store: Callable[[Request], SessionStore],
    catalog: Callable[[Request], Catalog],
    session_json: Callable[[StoredSession], dict[str, object]],
    read: params.Depends,
    write: params.Depends,
) -> APIRouter:
    """The router; ``read``/``write`` are the app's auth dependencies."""
    router = APIRouter()
    Read = [read]
    Write = [write]

    async def _call(coro: Awaitable[_T]) -> _T:
        try:
            return await coro
        except StoreUnavailable as exc:
            raise HTTPException(503, f"session store unavailable: {exc}") from None

    # --- live --------------------------------------------------------------------------------
    @router.get("/v1/sessions/stream", tags=["sessions"], dependencies=Read)
    async def stream(request: Request, session_id: str | None = None) -> StreamingResponse:
        """Server-sent events: ``sessions`` (the live list) every tick; with ``session_id``,
        ``trace`` (the session record and the steps new since the last message; the first one
        carries the whole trace, ``reset``: true) and ``closed`` when it left the live store
        (``in_history``: whether the history has it). Reconnect after the stream ends."""
        s = store(request)

        async def gen() -> AsyncIterator[bytes]:
            loop = asyncio.get_running_loop()
            end = loop.time() + STREAM_MAX_S
            last_step: int | None = None
            closed = False
            yield b"retry: 1000\n\n"
            while loop.time() < end and not await request.is_disconnected():
                try:
                    recs = await s.list_sessions(limit=100)
                    yield _sse("sessions", {"sessions": [session_json(r) for r in recs]})
                    if session_id and not closed:
                        try:
                            rec = await s.load(session_id)
                            new = rec.summary.steps if last_step is None else rec.last_step - last_step
                            limit = FULL_TRACE if last_step is None else max(64, new + 64)
                            trace = await s.trace(session_id, limit=limit)
                        except SessionNotFound:
                            closed = True
                            try:
                                await s.history(session_id)
                                in_history = True
                            except SessionNotFound:
                                in_history = False
                            yield _sse("closed", {"session_id": session_id, "in_history": in_history})
                        else:
                            reset = last_step is None
                            fresh = [e for e in trace if reset or e.step_index > (last_step or -1)]
                            if reset or fresh:
                                yield _sse(
                                    "trace",
                                    {
                                        **session_json(rec),
                                        "slot_names": list(rec.meta.slot_names),
                                        "detectors": detectors_json(rec.meta),
                                        "control_hz": rec.meta.control_hz,
                                        "reset": reset,
                                        "trace": trace_columns(fresh, rec.meta.control_hz),
                                    },
                                )
                            if fresh:
                                last_step = fresh[-1].step_index
                            elif reset:
                                last_step = -1
                except StoreUnavailable as exc:
                    yield _sse("error", {"detail": f"session store unavailable: {exc}"})
                await asyncio.sleep(STREAM_TICK_S)

        return StreamingResponse(
            gen(),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
        )

    # --- history -----------------------------------------------------------------------------
    @router.get("/v1/sessions/history", tags=["history"], dependencies=Read)
    async def list_history(
        request: Request,
        robot_id: str | None = None,
        policy_id: str | None = None,
        calibration: Annotated[str | None, Query(description="calibration name or sha-256 version")] = None,
        outcome: Outcome | None = None,
        since_unix_ms: Annotated[int | None, Query(ge=0)] = None,
        until_unix_ms: Annotated[int | None, Query(ge=0)] = None,
        limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    ) -> dict[str, list[dict[str, object]]]:
        """Completed sessions, most recently closed first; every given filter must hold."""
        q = HistoryQuery(robot_id, policy_id, calibration, outcome, since_unix_ms, until_unix_ms, limit)
        recs = await _call(store(request).list_history(q))
        return {"sessions": [history_json(r) for r in recs]}

    async def _episode(request: Request, session_id: str) -> tuple[HistoryRecord, list[TraceEntry]]:
        s = store(request)
        try:
            rec = await _call(s.history(session_id))
            trace = await _call(s.history_trace(session_id, limit=FULL_TRACE))
        except SessionNotFound:
            raise HTTPException(404, f"no completed session {session_id!r} in the history") from None
        return rec, trace

    @router.get("/v1/sessions/history/{session_id}", tags=["history"], dependencies=Read)
    async def get_history(request: Request, session_id: str) -> dict[str, object]:
        """A completed session: its record, its full trace and its events."""
        rec, trace = await _episode(request, session_id)
        return {
            **history_json(rec),
            "trace": trace_columns(trace, rec.meta.control_hz),
            "events": events(trace, session_id),
        }

    @router.get("/v1/sessions/history/{session_id}/trace", tags=["history"], dependencies=Read)
    async def download_trace(
        request: Request, session_id: str, format: Literal["csv", "parquet"] = "csv"
    ) -> Response:
        """The trace as one row per step (slot similarities as ``sim_<slot>`` columns)."""
        rec, trace = await _episode(request, session_id)
        names, hz = list(rec.meta.slot_names), rec.meta.control_hz
        disposition = {"Content-Disposition": f'attachment; filename="{session_id}.{format}"'}
        if format == "csv":
            text = await run_in_threadpool(trace_csv, trace, names, hz)
            return Response(text, media_type="text/csv; charset=utf-8", headers=disposition)
        try:
            data = await run_in_threadpool(trace_parquet, trace, names, hz)
        except ImportError:
            raise HTTPException(
                501,
                "Parquet needs pyarrow on the admin server (pip install 'rewind-il[sim]'); use format=csv",
            ) from None
        return Response(data, media_type="application/vnd.apache.parquet", headers=disposition)

    @router.put("/v1/sessions/history/{session_id}/label", tags=["history"], dependencies=Write)
    async def set_label(request: Request, session_id: str, body: LabelBody) -> dict[str, object]:
        """Label a completed session ``success`` or ``failure`` (replaces an earlier label)."""
        try:
            rec = await _call(store(request).set_label(session_id, body.label))
        except SessionNotFound:
            raise HTTPException(404, f"no completed session {session_id!r} in the history") from None
        return history_json(rec)

    @router.delete(
        "/v1/sessions/history/{session_id}/label", status_code=204, tags=["history"], dependencies=Write
    )
    async def clear_label(request: Request, session_id: str) -> Response:
        try:
            await _call(store(request).set_label(session_id, None))
        except SessionNotFound:
            raise HTTPException(404, f"no completed session {session_id!r} in the history") from None
        return Response(status_code=204)

    # --- artifact details ----------------------------------------------------------------------
    @router.get("/v1/{kind}/{name}/versions/{selector}/details", tags=["artifacts"], dependencies=Read)
    def details(request: Request, kind: ArtifactKind, name: str, selector: str) -> dict[str, object]:
        """What the artifact's page shows (a calibration: thresholds, alpha, n, detectors, policy
        digest; a checkpoint DB: slots, chosen episodes, gates, template similarities)."""
        cat = catalog(request)
        info = cat.get(kind, name, selector)
        files = {f: cat.read_file(kind, name, info.version, f).read_bytes() for f in kind.files}
        body = calibration_details(files) if kind is ArtifactKind.CALIBRATION else db_details(files)
        return {**info.to_json(), "details": body}

    # --- pages ---------------------------------------------------------------------------------
    def page(file: str) -> HTMLResponse:
        return HTMLResponse((PAGES / file).read_text(encoding="utf-8"))

    @router.get("/", response_class=HTMLResponse, include_in_schema=False)
    def live_page() -> HTMLResponse:
        return page("live.html")

    @router.get("/history", response_class=HTMLResponse, include_in_schema=False)
    def history_page() -> HTMLResponse:
        return page("history.html")

    @router.get("/history/{session_id}", response_class=HTMLResponse, include_in_schema=False)
    def episode_page(session_id: str) -> HTMLResponse:
        return page("episode.html")

    @router.get("/artifacts", response_class=HTMLResponse, include_in_schema=False)
    def artifacts_page() -> HTMLResponse:
        return page("artifacts.html")

    @router.get(
        "/artifacts/calibrations/{name}/{selector}", response_class=HTMLResponse, include_in_schema=False
    )
    def calibration_page(name: str, selector: str) -> HTMLResponse:
        return page("calibration.html")

    @router.get(
        "/artifacts/checkpoint-dbs/{name}/{selector}", response_class=HTMLResponse, include_in_schema=False
    )
    def db_page(name: str, selector: str) -> HTMLResponse:
        return page("checkpoint_db.html")

    return router
