"""schemathesis against the admin's own OpenAPI document, over real HTTP (uvicorn on port 0) with a
real Redis behind the sessions view and build roots configured: for every operation, generated
valid and invalid requests (with and without the token) never get a 5xx."""

from __future__ import annotations

import schemathesis
from admin_helpers import AdminServer  # tests/services/admin
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from svc_helpers import cal_files, db_files, make_calibration, make_db

from services.admin.settings import AdminSettings

TOKEN = "admin-token"
DIGEST = "ab" * 32
PER_OPERATION = 12  # examples per operation and generation mode


def test_no_admin_operation_answers_a_server_error(tmp_path, redis_server):
    roots = tmp_path / "roots"
    roots.mkdir()
    admin = AdminServer(
        AdminSettings(
            data_dir=tmp_path / "admin", auth_token=TOKEN, max_upload_bytes=200_000,
            state_url=redis_server.url, build_roots=[roots],
        )
    )  # fmt: skip
    try:
        import httpx

        auth = {"Authorization": f"Bearer {TOKEN}"}
        with httpx.Client(base_url=admin.url, headers=auth) as c:  # something to find
            db = db_files(make_db(DIGEST, feature_dim=4), tmp_path / "db")
            files = [("files", (n, d, "application/octet-stream")) for n, d in db.items()]
            assert c.post(
                "/v1/checkpoint-dbs/db/versions", files=files, data={"alias": "production"}
            ).is_success
            cal = cal_files(make_calibration(DIGEST, action_dim=2, chunk_size=4, threshold=0.1))
            files = [("files", (n, d, "application/octet-stream")) for n, d in cal.items()]
            assert c.post("/v1/calibrations/cal/versions", files=files).is_success
        schema = schemathesis.openapi.from_url(f"{admin.url}/openapi.json")
        operations = [result.ok() for result in schema.get_all_operations()]
        assert len(operations) >= 12
        sent = 0
        for op in operations:
            for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):

                @settings(
                    max_examples=PER_OPERATION, deadline=None, database=None,
                    suppress_health_check=list(HealthCheck),
                )  # fmt: skip
                @given(case=op.as_strategy(generation_mode=mode), with_token=st.booleans())
                def check(case, with_token: bool) -> None:
                    nonlocal sent
                    headers = auth if with_token else {}
                    response = case.call(base_url=admin.url, headers=headers, timeout=30)
                    sent += 1
                    case.validate_response(response, checks=[not_a_server_error], headers=headers)

                try:
                    check()
                except Unsatisfiable:
                    # An operation with nothing to get wrong (no parameters, no body) has no
                    # negative cases.
                    assert mode is GenerationMode.NEGATIVE, op.label
        print(f"schemathesis: {sent} requests over {len(operations)} operations")
        assert sent >= 4 * len(operations)  # operations without parameters run once or twice
        with httpx.Client(base_url=admin.url) as c:
            assert c.get("/healthz").status_code == 200
    finally:
        admin.stop()
