"""The operator's view over real HTTP: a safeguard (real gRPC, real Redis) runs a session that
respawns; the admin streams it (server-sent events), lists it in the history when it closes,
serves its trace as JSON, CSV and Parquet, takes a label, and describes calibrations and DBs;
/docs and /redoc load only local assets; /metrics comes from prometheus_client."""

from __future__ import annotations

import csv
import io
import json

import httpx
import pyarrow.parquet as pq
import pytest
from admin_helpers import AdminServer
from svc_helpers import cal_files, db_files, episode, local_setup

from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from rewind.conformal import calibrate
from rewind.tide import TideSettings
from services.admin.settings import AdminSettings
from services.common.channel import aio_channel
from services.common.tensors import encode_tensor
from services.safeguard.server import create_server
from services.safeguard.settings import SafeguardSettings

TOKEN = "view-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
DIGEST = "fa" * 32


def sse_messages(text: str) -> list[tuple[str, dict]]:
    out = []
    for block in text.split("\n\n"):
        ev, data = "message", ""
        for line in block.splitlines():
            if line.startswith("event: "):
                ev = line[7:]
            elif line.startswith("data: "):
                data += line[6:]
        if data:
            out.append((ev, json.loads(data)))
    return out


async def read_stream(
    c: httpx.AsyncClient, url: str, until: set[str], limit_s: float = 60
) -> list[tuple[str, dict]]:
    """Read server-sent events until one of ``until`` arrived (bounded by the stream's own end)."""
    buf, seen = "", []
    async with c.stream("GET", url, timeout=limit_s) as r:
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/event-stream")
        async for chunk in r.aiter_text():
            buf += chunk
            *done, buf = buf.split("\n\n")
            for msg in sse_messages("\n\n".join(done)):
                seen.append(msg)
            if any(ev in until for ev, _ in seen):
                break
    return seen


async def test_live_stream_history_downloads_labels_and_artifact_pages(tmp_path, redis_server):
    setup = local_setup(tmp_path / "artifacts", DIGEST, chunk_size=8, action_dim=4, feature_dim=12)
    server = create_server(SafeguardSettings(port=0, artifacts_dir=setup.root, state_url=redis_server.url))
    await server.start()
    view = AdminServer(
        AdminSettings(data_dir=tmp_path / "admin", state_url=redis_server.url, auth_token=TOKEN)
    )
    try:
        async with aio_channel(server.address) as ch, httpx.AsyncClient(base_url=view.url) as c:
            stub = sg_grpc.SafeguardServiceStub(ch)
            opened = await stub.OpenSession(
                sg_pb2.OpenSessionRequest(robot_id="arm-7", checkpoint_db="db", calibration="cal", mode=1)
            )
            sid = opened.session_id
            steps = episode(setup, 70, jump_at=45)

            async def step(t: int) -> None:
                c_, f, p = steps[t]
                req = sg_pb2.EvaluateRequest(
                    session_id=sid, step_index=t, chunk=encode_tensor(c_), feature=encode_tensor(f),
                    proprio=encode_tensor(p),
                )  # fmt: skip
                await stub.Evaluate(req)

            for t in range(30):
                await step(t)
            # The live stream: the list, then the whole trace so far.
            msgs = await read_stream(c, f"/v1/sessions/stream?session_id={sid}", {"trace"})
            lists = [d for ev, d in msgs if ev == "sessions"]
            assert [s["session_id"] for s in lists[0]["sessions"]] == [sid]
            first = next(d for ev, d in msgs if ev == "trace")
            assert first["reset"] is True
            assert first["trace"]["step_index"] == list(range(30))
            assert first["slot_names"] == ["slot0", "slot1"]
            assert first["control_hz"] == 30.0
            assert first["trace"]["t_s"][3] == pytest.approx(0.1)

            for t in range(30, 70):
                await step(t)
            await stub.CloseSession(sg_pb2.CloseSessionRequest(session_id=sid))
            msgs = await read_stream(c, f"/v1/sessions/stream?session_id={sid}", {"closed"})
            closed = next(d for ev, d in msgs if ev == "closed")
            assert closed == {"session_id": sid, "in_history": True}
            assert (await c.get("/v1/sessions")).json()["sessions"] == []

            # History: listed, filtered, the full trace with its events.
            listed = (await c.get("/v1/sessions/history")).json()["sessions"]
            assert [s["session_id"] for s in listed] == [sid]
            assert listed[0]["outcome"] == "unlabelled"
            assert listed[0]["summary"]["respawns"] == 1
            assert (await c.get("/v1/sessions/history", params={"robot_id": "nobody"})).json()[
                "sessions"
            ] == []
            assert (
                len((await c.get("/v1/sessions/history", params={"calibration": "cal"})).json()["sessions"])
                == 1
            )
            assert (await c.get("/v1/sessions/history", params={"outcome": "maybe"})).status_code == 422
            assert (await c.get("/v1/sessions/history", params={"limit": 0})).status_code == 422
            ep = (await c.get(f"/v1/sessions/history/{sid}")).json()
            assert ep["trace"]["step_index"] == list(range(70))
            respawn = [e for e in ep["events"] if e["event"] == "respawn"]
            assert len(respawn) == 1
            assert respawn[0]["detector"] == "tide"
            assert respawn[0]["target_slot_name"] == "start"
            assert (await c.get("/v1/sessions/history/nope")).status_code == 404

            # Downloads: CSV and Parquet, one row per step, similarities by slot name.
            r = await c.get(f"/v1/sessions/history/{sid}/trace", params={"format": "csv"})
            assert r.status_code == 200
            assert r.headers["content-type"].startswith("text/csv")
            rows = list(csv.DictReader(io.StringIO(r.text)))
            assert len(rows) == 70
            assert {"sim_slot0", "sim_slot1", "tide", "event", "t_s"} <= set(rows[0])
            assert [row["event"] for row in rows].count("respawn") == 1
            r = await c.get(f"/v1/sessions/history/{sid}/trace", params={"format": "parquet"})
            assert r.status_code == 200
            table = pq.read_table(io.BytesIO(r.content))
            assert table.num_rows == 70
            assert table.column("step_index").to_pylist() == list(range(70))
            assert (
                await c.get(f"/v1/sessions/history/{sid}/trace", params={"format": "xls"})
            ).status_code == 422

            # Labels: writes need the token; bad labels are refused; a live or unknown id is 404.
            url = f"/v1/sessions/history/{sid}/label"
            assert (await c.put(url, json={"label": "success"})).status_code == 401
            assert (await c.put(url, json={"label": "great"}, headers=AUTH)).status_code == 422
            assert (
                await c.put("/v1/sessions/history/nope/label", json={"label": "success"}, headers=AUTH)
            ).status_code == 404
            r = await c.put(url, json={"label": "success"}, headers=AUTH)
            assert r.status_code == 200
            assert r.json()["label"] == "success"
            assert [
                s["session_id"]
                for s in (await c.get("/v1/sessions/history", params={"outcome": "success"})).json()[
                    "sessions"
                ]
            ] == [sid]
            assert (await c.delete(url, headers=AUTH)).status_code == 204
            assert (await c.get(f"/v1/sessions/history/{sid}")).json()["label"] is None

            # Artifact details: a calibration with its scores, a DB with its slots.
            series = [[0.1 * (i % 5) + 0.01 * e for i in range(40)] for e in range(12)]
            cal = calibrate(
                series, tide=TideSettings(action_scale=[1.0] * 4), chunk_size=8, policy_digest=DIGEST,
                alpha=0.1, trim=2, mode="episode_max",
            )  # fmt: skip
            files = [("files", (k, v, "application/octet-stream")) for k, v in cal_files(cal).items()]
            r = await c.post(
                "/v1/calibrations/pp/versions", files=files, data={"alias": "production"}, headers=AUTH
            )
            assert r.status_code == 201, r.text
            d = (await c.get("/v1/calibrations/pp/versions/production/details")).json()
            assert d["details"]["policy_digest"] == DIGEST
            assert d["details"]["alpha"] == 0.1
            tide = d["details"]["detectors"][0]
            assert tide["detector"] == "tide"
            assert len(tide["scores"]) == 12 == d["details"]["n_scores"]
            files = [
                ("files", (k, v, "application/octet-stream"))
                for k, v in db_files(setup.db, tmp_path / "db").items()
            ]
            assert (
                await c.post("/v1/checkpoint-dbs/pick/versions", files=files, headers=AUTH)
            ).status_code == 201
            versions = (await c.get("/v1/checkpoint-dbs/pick/versions")).json()["versions"]
            d = (await c.get(f"/v1/checkpoint-dbs/pick/versions/{versions[0]['version']}/details")).json()[
                "details"
            ]
            assert d["slot_names"] == ["slot0", "slot1"]
            assert d["template_similarity"][0][0] == pytest.approx(1.0)
            assert (await c.get("/v1/checkpoint-dbs/pick/versions/nope/details")).status_code == 404

            # Pages, docs from local assets only, metrics.
            for path in ("/", "/history", f"/history/{sid}", "/artifacts", "/artifacts/calibrations/pp/production",
                         "/artifacts/checkpoint-dbs/pick/production"):  # fmt: skip
                r = await c.get(path)
                assert r.status_code == 200, path
                assert "/static/rewind/view.js" in r.text, path
            for path, asset in (
                ("/docs", "/static/swagger-ui/swagger-ui-bundle.js"),
                ("/redoc", "/static/redoc/redoc.standalone.js"),
            ):
                page = (await c.get(path)).text
                assert asset in page
                assert "cdn." not in page
                assert "fonts.googleapis" not in page
                assert (await c.get(asset)).status_code == 200
            metrics = await c.get("/metrics")
            assert metrics.headers["content-type"].startswith("text/plain")
            assert "rewind_sessions_history 1.0" in metrics.text
            assert 'rewind_admin_http_requests_total{method="GET"' in metrics.text
    finally:
        view.stop()
        await server.stop(0)
