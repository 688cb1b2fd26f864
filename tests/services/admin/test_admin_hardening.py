"""Regressions from the fault and bad-input campaign (issue 14, items 2, 6 and 8) over real HTTP:
an upload racing a delete of the same bytes, bodies refused before they are read, calibrations
that can never alarm refused as aliases."""

from __future__ import annotations

import socket
import threading
import time

import httpx
import pytest
from admin_helpers import AdminServer
from svc_helpers import cal_files, db_files, make_calibration, make_db

from services.admin.catalog import Catalog, validate
from services.admin.settings import AdminSettings
from services.common.artifacts import ArtifactKind

TOKEN = "admin-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
DIGEST = "ab" * 32


@pytest.fixture
def admin(tmp_path):
    server = AdminServer(
        AdminSettings(data_dir=tmp_path / "admin", auth_token=TOKEN, max_upload_bytes=200_000)
    )
    yield server
    server.stop()


def multipart(files: dict[str, bytes]) -> list[tuple[str, tuple[str, bytes, str]]]:
    return [("files", (name, data, "application/octet-stream")) for name, data in files.items()]


# --- item 2 ---------------------------------------------------------------------------------------


def test_upload_racing_a_delete_of_the_same_bytes_never_loses_the_blob(tmp_path):
    """Delete ``a@v`` while the same bytes are uploaded as ``b``: b's version must keep its files."""
    catalog = Catalog(tmp_path / "catalog")
    files = db_files(make_db(DIGEST, feature_dim=8), tmp_path / "db")
    summary = validate(ArtifactKind.CHECKPOINT_DB, files)
    kind = ArtifactKind.CHECKPOINT_DB
    try:
        for i in range(40):
            version = catalog.put(kind, "a", files, summary).version
            barrier = threading.Barrier(2)

            def delete_a(barrier: threading.Barrier, version: str) -> None:
                barrier.wait()
                catalog.delete_version(kind, "a", version)

            t = threading.Thread(target=delete_a, args=(barrier, version))
            t.start()
            barrier.wait()
            catalog.put(kind, f"b{i}", files, summary)
            t.join()
            for info in catalog.versions(kind, f"b{i}"):
                for f in kind.files:
                    path = catalog.read_file(kind, f"b{i}", info.version, f)
                    assert path.read_bytes() == files[f], f"round {i}: listed version without {f}"
            catalog.delete_version(kind, f"b{i}", version)
    finally:
        catalog.close()


# --- item 6 ---------------------------------------------------------------------------------------


def _raw_post(url: str, headers: dict[str, str], body: bytes, *, chunked: bool = False) -> tuple[int, float]:
    """POST ``body`` on a raw socket and read the status line; returns (status, seconds taken).

    With Content-Length larger than the bytes sent, a server that waits for the body never
    answers (the socket's timeout makes that a failure, not a hang)."""
    host, port = url.removeprefix("http://").split(":")
    t0 = time.monotonic()
    with socket.create_connection((host, int(port)), timeout=20) as s:
        head = "POST /v1/calibrations/c/versions HTTP/1.1\r\nHost: x\r\n"
        head += "".join(f"{k}: {v}\r\n" for k, v in headers.items())
        s.sendall((head + "\r\n").encode())
        try:
            if chunked:
                for start in range(0, len(body), 65536):
                    piece = body[start : start + 65536]
                    s.sendall(f"{len(piece):x}\r\n".encode() + piece + b"\r\n")
            else:
                s.sendall(body)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the server answered and closed while we were still sending
        status = s.recv(64).split(b" ")[1]
    return int(status), time.monotonic() - t0


def test_unauthenticated_or_oversized_bodies_are_refused_before_they_are_read(admin):
    form = {"Content-Type": "multipart/form-data; boundary=x"}
    # 1 GiB announced, a few bytes sent: the answer cannot wait for the body.
    status, _ = _raw_post(admin.url, {**form, "Content-Length": str(2**30)}, b"--x\r\n")
    assert status == 401
    status, _ = _raw_post(admin.url, {**form, **AUTH, "Content-Length": str(2**30)}, b"--x\r\n")
    assert status == 413
    # Chunked (no Content-Length): refused once the stream passes the limit, not at its end.
    part = b'--x\r\nContent-Disposition: form-data; name="files"; filename="calibration.json"\r\n\r\n'
    status, _ = _raw_post(
        admin.url, {**form, **AUTH, "Transfer-Encoding": "chunked"}, part + b"x" * 2_000_000, chunked=True
    )
    assert status == 413
    # ... and the admin still serves.
    with httpx.Client(base_url=admin.url) as c:
        assert c.get("/healthz").status_code == 200
        cal = make_calibration(DIGEST, action_dim=2, chunk_size=4, threshold=0.1)
        r = c.post("/v1/calibrations/c/versions", files=multipart(cal_files(cal)), headers=AUTH)
        assert r.status_code == 201, r.text


# --- item 8 ---------------------------------------------------------------------------------------


def test_a_calibration_that_never_alarms_cannot_be_aliased(admin):
    never = cal_files(make_calibration(DIGEST, action_dim=2, chunk_size=4, threshold=float("inf")))
    with httpx.Client(base_url=admin.url) as c:
        r = c.post(
            "/v1/calibrations/c/versions", files=multipart(never), data={"alias": "production"}, headers=AUTH
        )
        assert r.status_code == 422
        assert "not a finite number" in r.json()["detail"]
        assert c.get("/v1/calibrations/c/versions").status_code in (200, 404)
        assert c.get("/v1/calibrations/c/versions/production").status_code == 404  # nothing moved
        # Stored without an alias it may be (for inspection), but not aliased afterwards.
        r = c.post("/v1/calibrations/c/versions", files=multipart(never), headers=AUTH)
        assert r.status_code == 201
        version = r.json()["version"]
        assert r.json()["summary"]["threshold"] == "inf"
        r = c.put("/v1/calibrations/c/aliases/production", json={"version": version}, headers=AUTH)
        assert r.status_code == 422
        assert c.get("/v1/calibrations/c/versions/production").status_code == 404
        # Another alias may point at it: the placeholder a monitor session records with.
        r = c.put("/v1/calibrations/c/aliases/monitor", json={"version": version}, headers=AUTH)
        assert r.status_code == 200, r.text
        assert c.get("/v1/calibrations/c/versions/production").status_code == 404
