"""`rewind push` against the real admin over HTTP (uvicorn on port 0)."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest
from admin_helpers import AdminServer
from svc_helpers import cal_files, db_files, make_calibration, make_db

from rewind.cli import main
from services.admin.settings import AdminSettings
from services.common.artifacts import artifact_digest

TOKEN = "push-token"
DIGEST = "ab" * 32


@pytest.fixture
def admin(tmp_path: Path):
    server = AdminServer(AdminSettings(data_dir=tmp_path / "admin", auth_token=TOKEN))
    yield server
    server.stop()


@pytest.fixture
def artifacts(tmp_path: Path) -> Path:
    """The layout `rewind calibrate` / `rewind build-db` write under an artifacts root."""
    root = tmp_path / "artifacts"
    cal_dir = root / "calibrations" / "pick"
    cal_dir.mkdir(parents=True)
    for name, data in cal_files(make_calibration(DIGEST, action_dim=7, chunk_size=50, threshold=0.3)).items():
        (cal_dir / name).write_bytes(data)
    (cal_dir / "pooled.json").write_bytes((cal_dir / "calibration.json").read_bytes())  # extra files are fine
    db_files(make_db(DIGEST, feature_dim=16), root / "checkpoint-dbs" / "pick")
    return root


def _versions(admin: AdminServer, kind: str, name: str) -> list[dict]:
    return httpx.get(f"{admin.url}/v1/{kind}/{name}/versions").json()["versions"]


def test_push_uploads_both_kinds_and_moves_the_alias(
    admin: AdminServer, artifacts: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("REWIND_TOKEN", TOKEN)
    cal_dir = artifacts / "calibrations" / "pick"
    argv = ["push", "calibration", "pick", str(cal_dir), "--admin", admin.url, "--alias", "production"]
    assert main(argv) == 0
    version = artifact_digest({"calibration.json": (cal_dir / "calibration.json").read_bytes()})
    assert version[:12] in capsys.readouterr().out
    r = httpx.get(f"{admin.url}/v1/calibrations/pick/versions/production")
    assert r.status_code == 200
    assert r.json()["version"] == version
    # The JSON file alone is a calibration too; identical content is the same version.
    assert main(["push", "calibration", "pick", str(cal_dir / "calibration.json"), "--admin", admin.url]) == 0
    assert len(_versions(admin, "calibrations", "pick")) == 1

    db_dir = artifacts / "checkpoint-dbs" / "pick"
    assert (
        main(["push", "checkpoint-db", "pick", str(db_dir), "--admin", admin.url, "--alias", "staging"]) == 0
    )
    files = {f: (db_dir / f).read_bytes() for f in ("checkpoint_db.json", "checkpoint_db.safetensors")}
    info = httpx.get(f"{admin.url}/v1/checkpoint-dbs/pick/versions/staging").json()
    assert info["version"] == artifact_digest(files)
    assert info["summary"]["feature_dim"] == 16


def test_push_errors_are_one_line_and_change_nothing(
    admin: AdminServer, artifacts: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cal_dir = artifacts / "calibrations" / "pick"
    monkeypatch.delenv("REWIND_TOKEN", raising=False)
    with pytest.raises(SystemExit, match=r"refused the calibration \(401"):
        main(["--debug", "push", "calibration", "pick", str(cal_dir), "--admin", admin.url])
    token = tmp_path / "token"
    token.write_text(TOKEN + "\n")
    base = ["--admin", admin.url, "--token-file", str(token)]
    (artifacts / "checkpoint-dbs" / "pick" / "checkpoint_db.safetensors").unlink()
    with pytest.raises(SystemExit, match=r"missing checkpoint_db\.safetensors"):
        main(["--debug", "push", "checkpoint-db", "pick", str(artifacts / "checkpoint-dbs" / "pick"), *base])
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "calibration.json").write_text('{"format": "nope"}')
    with pytest.raises(SystemExit, match="not a valid calibration"):
        main(["--debug", "push", "calibration", "pick", str(bad), *base])
    with pytest.raises(SystemExit, match=r"refused the calibration \(422"):
        main(["--debug", "push", "calibration", "bad name!", str(cal_dir), *base])
    with pytest.raises(SystemExit, match="unreachable"):
        main(
            [
                "--debug",
                "push",
                "calibration",
                "pick",
                str(cal_dir),
                "--admin",
                "http://127.0.0.1:9",
                "--timeout",
                "5",
            ]
        )
    assert httpx.get(f"{admin.url}/v1/calibrations").json() == {"names": []}
    assert httpx.get(f"{admin.url}/v1/checkpoint-dbs").json() == {"names": []}
