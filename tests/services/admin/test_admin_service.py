"""The admin over real HTTP (uvicorn on port 0): versions, validation, aliases, auth, durability,
the sessions view and metrics; and a safeguard that fetches its artifacts from it."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
from admin_helpers import AdminServer
from svc_helpers import cal_files, db_files, episode, make_calibration, make_db

from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from services.admin.settings import AdminSettings
from services.common.artifacts import artifact_digest
from services.common.channel import aio_channel
from services.common.tensors import encode_tensor
from services.safeguard.server import create_server
from services.safeguard.settings import SafeguardSettings

TOKEN = "admin-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
DIGEST = "ef" * 32


@pytest.fixture
def admin_settings(tmp_path):
    return AdminSettings(data_dir=tmp_path / "admin", auth_token=TOKEN, max_upload_bytes=200_000)


@pytest.fixture
def admin(admin_settings):
    server = AdminServer(admin_settings)
    yield server
    server.stop()


def multipart(files: dict[str, bytes]) -> list[tuple[str, tuple[str, bytes, str]]]:
    return [("files", (name, data, "application/octet-stream")) for name, data in files.items()]


def test_upload_validate_alias_download_and_durability(admin_settings, tmp_path):
    admin = AdminServer(admin_settings)
    db1 = db_files(make_db(DIGEST, feature_dim=12, seed=1), tmp_path / "db1")
    db2 = db_files(make_db(DIGEST, feature_dim=12, seed=2), tmp_path / "db2")
    try:
        with httpx.Client(base_url=admin.url) as c:
            assert c.post("/v1/checkpoint-dbs/pick/versions", files=multipart(db1)).status_code == 401
            r = c.post(
                "/v1/checkpoint-dbs/pick/versions",
                files=multipart(db1),
                data={"alias": "production"},
                headers=AUTH,
            )
            assert r.status_code == 201, r.text
            v1 = r.json()["version"]
            assert v1 == artifact_digest(db1)
            assert r.json()["summary"]["feature_dim"] == 12
            assert r.json()["aliases"] == ["production"]
            v2 = c.post("/v1/checkpoint-dbs/pick/versions", files=multipart(db2), headers=AUTH).json()[
                "version"
            ]
            assert c.get("/v1/checkpoint-dbs/pick/versions/production").json()["version"] == v1
            # Moving the alias is one request, atomic in the catalogue.
            r = c.put("/v1/checkpoint-dbs/pick/aliases/production", json={"version": v2}, headers=AUTH)
            assert r.status_code == 200, r.text
            assert c.get("/v1/checkpoint-dbs/pick/versions/production").json()["version"] == v2
            for name, data in db2.items():
                got = c.get(f"/v1/checkpoint-dbs/pick/versions/{v2}/files/{name}")
                assert got.status_code == 200
                assert got.content == data
            assert c.delete(f"/v1/checkpoint-dbs/pick/versions/{v2}", headers=AUTH).status_code == 409
            assert c.delete(f"/v1/checkpoint-dbs/pick/versions/{v1}", headers=AUTH).status_code == 204
            assert c.get(f"/v1/checkpoint-dbs/pick/versions/{v1}").status_code == 404
            assert c.get("/v1/checkpoint-dbs").json() == {"names": ["pick"]}
            assert c.get("/openapi.json").status_code == 200
            assert c.get("/healthz").status_code == 200
            assert c.get("/readyz").json()["ready"] is True
            metrics = c.get("/metrics").text
            assert "rewind_admin_http_requests_total" in metrics
            assert "rewind_admin_http_request_duration_seconds_bucket" in metrics
    finally:
        admin.stop()
    restarted = AdminServer(admin_settings)  # same data directory: everything is still there
    try:
        with httpx.Client(base_url=restarted.url) as c:
            info = c.get("/v1/checkpoint-dbs/pick/versions/production").json()
            assert info["version"] == v2
            assert (
                c.get(f"/v1/checkpoint-dbs/pick/versions/{v2}/files/checkpoint_db.safetensors").content
                == (db2["checkpoint_db.safetensors"])
            )
    finally:
        restarted.stop()


def test_malformed_uploads_change_nothing(admin, tmp_path):
    good = db_files(make_db(DIGEST, feature_dim=12), tmp_path / "db")
    with httpx.Client(base_url=admin.url, headers=AUTH) as c:
        v = c.post(
            "/v1/checkpoint-dbs/pick/versions", files=multipart(good), data={"alias": "production"}
        ).json()
        tampered = dict(good)
        blob = bytearray(good["checkpoint_db.safetensors"])
        blob[-1] ^= 0xFF
        tampered["checkpoint_db.safetensors"] = bytes(blob)
        bad_cases = {
            "tampered tensors": multipart(tampered),
            "missing file": multipart({"checkpoint_db.json": good["checkpoint_db.json"]}),
            "extra file": multipart({**good, "evil.py": b"import os"}),
            "not json": multipart({**good, "checkpoint_db.json": b"{nope"}),
        }
        for name, files in bad_cases.items():
            r = c.post("/v1/checkpoint-dbs/pick/versions", files=files, data={"alias": "production"})
            assert r.status_code == 422, (name, r.text)
        r = c.post(
            "/v1/checkpoint-dbs/pick/versions",
            files=multipart(good),
            data={"expect_policy_digest": "0" * 64, "alias": "production"},
        )
        assert r.status_code == 422
        r = c.post("/v1/checkpoint-dbs/pick/versions", files=multipart(good), data={"expect_feature_dim": 99})
        assert r.status_code == 422
        big = {"calibration.json": b" " * 300_000}
        assert c.post("/v1/calibrations/cal/versions", files=multipart(big)).status_code == 413
        nan_cal = make_calibration(DIGEST, action_dim=4, chunk_size=8, threshold=0.1).to_json()
        nan_cal = nan_cal.replace('"alpha": 0.01', '"alpha": NaN')
        assert (
            c.post(
                "/v1/calibrations/cal/versions", files=multipart({"calibration.json": nan_cal.encode()})
            ).status_code
            == 422
        )
        assert c.post("/v1/checkpoint-dbs/bad name/versions", files=multipart(good)).status_code in (404, 422)
        versions = c.get("/v1/checkpoint-dbs/pick/versions").json()["versions"]
        assert [x["version"] for x in versions] == [v["version"]]
        assert c.get("/v1/checkpoint-dbs/pick/versions/production").json()["version"] == v["version"]
        assert c.get("/v1/calibrations").json() == {"names": []}


async def test_safeguard_fetches_pinned_versions_from_the_admin(admin, tmp_path, redis_server):
    db = make_db(DIGEST, feature_dim=12)
    cal = make_calibration(DIGEST, action_dim=4, chunk_size=8, threshold=0.05)
    async with httpx.AsyncClient(base_url=admin.url, headers=AUTH) as c:
        r = await c.post(
            "/v1/checkpoint-dbs/pick/versions",
            files=multipart(db_files(db, tmp_path / "d")),
            data={"alias": "production"},
        )
        db_version = r.json()["version"]
        r = await c.post(
            "/v1/calibrations/cal/versions", files=multipart(cal_files(cal)), data={"alias": "production"}
        )
        cal_version = r.json()["version"]
    server = create_server(
        SafeguardSettings(
            port=0,
            admin_url=admin.url,
            admin_token=TOKEN,
            cache_dir=tmp_path / "cache",
            state_url=redis_server.url,
        )
    )
    await server.start()
    view = AdminServer(
        AdminSettings(data_dir=tmp_path / "admin2", state_url=redis_server.url, auth_token=TOKEN)
    )
    try:
        async with aio_channel(server.address) as ch:
            stub = sg_grpc.SafeguardServiceStub(ch)
            opened = await stub.OpenSession(
                sg_pb2.OpenSessionRequest(
                    robot_id="r", checkpoint_db="pick", calibration=f"cal@{cal_version}", mode=1
                )
            )
            assert opened.checkpoint_db.version == db_version
            assert opened.checkpoint_db.requested == "pick"
            assert opened.calibration.version == cal_version
            assert (tmp_path / "cache" / "checkpoint-dbs" / db_version / "checkpoint_db.json").exists()

            class S:
                chunk_size, action_dim, feature_dim = 8, 4, 12

            S.db = db
            for t, (ch_, f, p) in enumerate(episode(S, 20)):
                await stub.Evaluate(
                    sg_pb2.EvaluateRequest(
                        session_id=opened.session_id, step_index=t, chunk=encode_tensor(ch_),
                        feature=encode_tensor(f), proprio=encode_tensor(p),
                    )
                )  # fmt: skip
        async with httpx.AsyncClient(base_url=view.url) as c:
            sessions = (await c.get("/v1/sessions")).json()["sessions"]
            assert [s["session_id"] for s in sessions] == [opened.session_id]
            detail = (await c.get(f"/v1/sessions/{opened.session_id}")).json()
            assert detail["summary"]["steps"] == 20
            assert detail["trace"]["step_index"] == list(range(20))
            assert len(detail["trace"]["similarities"][5]) == 2
            assert np.isfinite(detail["trace"]["threshold"][0])
            assert (await c.get("/v1/sessions/nope")).status_code == 404
            page = await c.get("/")
            assert page.status_code == 200
            assert 'id="tide-plot"' in page.text
            assert "rewind_session_steps 20" in (await c.get("/metrics")).text
    finally:
        view.stop()
        await server.stop(0)
