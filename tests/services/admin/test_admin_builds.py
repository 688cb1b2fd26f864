"""Server-side checkpoint-DB builds over real HTTP: a background job from a tiny LeRobot dataset and
the tiny seeded policy to a stored, aliased version; path restrictions; failures; restarts."""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path
from types import MappingProxyType

import httpx
import numpy as np
import pytest
import torch
from admin_helpers import AdminServer
from svc_helpers import TINY_POLICY, db_files, make_db

from rewind.commands import build_db
from rewind.data.episode import Episode
from rewind.data.lerobot import DatasetFeatures, write_dataset
from rewind.policies import read_spec
from rewind.templates import CheckpointDB
from services.admin.jobs import LOST, JobStore
from services.admin.settings import AdminSettings
from services.common.artifacts import ArtifactKind, artifact_digest

TOKEN = "admin-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
GRIPPER = 2  # the tiny policy's actions are (a0, a1, a2); a2 plays the gripper


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def write_tiny_dataset(
    root: Path, *, episodes: int = 3, length: int = 30, gripper_moves: bool = True
) -> Path:
    """Episodes for the tiny policy (state 5, actions 3, camera "top" 32x40) whose gripper closes
    and opens once (two heuristic keyframes), a little later in each episode."""
    rng = np.random.default_rng(0)
    eps = []
    for i in range(episodes):
        actions = (rng.normal(size=(length, 3)) * 0.1).astype(np.float32)
        actions[:, GRIPPER] = 1.0
        if gripper_moves:
            actions[10 + i : 20 + i, GRIPPER] = 0.0
        eps.append(
            Episode(
                index=i,
                task="pick",
                fps=50.0,
                states=rng.normal(size=(length, 5)).astype(np.float32),
                actions=actions,
                images=MappingProxyType({"top": rng.integers(0, 256, (length, 32, 40, 3), dtype=np.uint8)}),
            )
        )
    features = DatasetFeatures(
        state_names=tuple(f"s{i}" for i in range(5)),
        action_names=("a0", "a1", "a2"),
        cameras=MappingProxyType({"top": (32, 40)}),
        with_phase=False,
    )
    write_dataset(root, eps, fps=50.0, robot_type="sim", features=features)
    return root


@pytest.fixture
def roots(tmp_path: Path) -> Path:
    """A build root holding a dataset, a copy of the tiny policy and a manual annotation file."""
    root = tmp_path / "roots"
    write_tiny_dataset(root / "datasets" / "pick")
    shutil.copytree(TINY_POLICY, root / "policies" / "tiny")
    annotations = {
        "format": "rewind.keyframes/1",
        "source": "manual",
        "slot_names": ["grasp", "lift", "place"],
        "episodes": {"0": [3, 12, 25], "2": [4, 14, 27]},
    }
    (root / "annotations.json").write_text(json.dumps(annotations))
    return root


def settings(tmp_path: Path, roots: list[Path]) -> AdminSettings:
    return AdminSettings(data_dir=tmp_path / "admin", auth_token=TOKEN, build_roots=roots, build_threads=1)


def wait_done(c: httpx.Client, location: str, timeout_s: float = 60.0) -> dict:
    """Poll the job until it has finished (the condition), bounded by a deadline."""
    deadline = time.monotonic() + timeout_s
    while True:
        job = c.get(location).json()
        if job["status"] in ("succeeded", "failed"):
            return job
        assert time.monotonic() < deadline, f"job did not finish in {timeout_s} s: {job}"
        time.sleep(0.02)  # between polls only, so the poller does not starve the build thread


def test_build_job_stores_an_aliased_version_identical_to_the_cli(tmp_path, roots):
    admin = AdminServer(settings(tmp_path, [roots]))
    body = {
        "dataset": str(roots / "datasets" / "pick"),
        "policy": str(roots / "policies" / "tiny"),
        "keyframes": "heuristic",
        "gripper_dim": GRIPPER,
        "alias": "production",
    }
    try:
        with httpx.Client(base_url=admin.url) as c:
            assert c.post("/v1/checkpoint-dbs/pick/builds", json=body).status_code == 401
            r = c.post("/v1/checkpoint-dbs/pick/builds", json=body, headers=AUTH)
            assert r.status_code == 202, r.text
            location = r.headers["location"]
            assert location == f"/v1/jobs/{r.json()['id']}"
            assert r.json()["status"] in ("queued", "running", "succeeded")
            job = wait_done(c, location)
            assert job["status"] == "succeeded", job
            assert job["progress"] == {"done": 3, "total": 3, "fraction": 1.0}
            assert job["artifact"] == {"kind": "checkpoint-dbs", "name": "pick"}
            assert "2 slots from 3 episodes" in job["message"]
            version = job["version"]

            listed = c.get("/v1/checkpoint-dbs/pick/versions").json()["versions"]
            assert [v["version"] for v in listed] == [version]
            info = c.get("/v1/checkpoint-dbs/pick/versions/production").json()
            assert info["version"] == version
            spec = read_spec(TINY_POLICY)
            assert info["summary"]["policy_digest"] == spec.digest
            assert info["summary"]["slot_names"] == ["grasped", "placed"]
            files = {
                f: c.get(f"/v1/checkpoint-dbs/pick/versions/{version}/files/{f}").content
                for f in ArtifactKind.CHECKPOINT_DB.files
            }
            assert artifact_digest(files) == version

            # A manual-keyframe build of the same DB name moves the alias to the new version.
            manual = body | {
                "keyframes": "manual",
                "annotations": str(roots / "annotations.json"),
                "mode": "mean",
            }
            del manual["gripper_dim"]
            r = c.post("/v1/checkpoint-dbs/pick/builds", json=manual, headers=AUTH)
            assert r.status_code == 202, r.text
            job2 = wait_done(c, r.headers["location"])
            assert job2["status"] == "succeeded", job2
            assert job2["progress"]["total"] == 2
            info2 = c.get("/v1/checkpoint-dbs/pick/versions/production").json()
            assert info2["version"] == job2["version"] != version
            assert info2["summary"]["slot_names"] == ["grasp", "lift", "place"]
            assert [j["id"] for j in c.get("/v1/jobs").json()["jobs"]] == [job2["id"], job["id"]]
            assert c.get("/v1/jobs/nope").status_code == 404
            assert "rewind_admin_jobs_running 0" in c.get("/metrics").text
    finally:
        admin.stop()

    # The same inputs through `rewind build-db` give the same bytes, so the same version.
    out = tmp_path / "cli"
    args = argparse.Namespace(
        dataset=roots / "datasets" / "pick", policy=roots / "policies" / "tiny", keyframes="heuristic",
        annotations=None, slots="grasped,placed", gripper_dim=GRIPPER, mode="kde", threads=1, out=out,
    )  # fmt: skip
    assert build_db.run(args) == 0
    cli_files = {f: (out / f).read_bytes() for f in ArtifactKind.CHECKPOINT_DB.files}
    assert cli_files == files
    assert CheckpointDB.load(out).policy_digest == spec.digest


def test_builds_disabled_and_paths_restricted(tmp_path, roots):
    outside = write_tiny_dataset(tmp_path / "elsewhere" / "pick")
    (roots / "escape").symlink_to(outside)
    body = {"dataset": str(roots / "datasets" / "pick"), "policy": str(roots / "policies" / "tiny")}
    disabled = AdminServer(settings(tmp_path, []))
    try:
        with httpx.Client(base_url=disabled.url) as c:
            assert c.post("/v1/checkpoint-dbs/pick/builds", json=body).status_code == 401
            r = c.post("/v1/checkpoint-dbs/pick/builds", json=body, headers=AUTH)
            assert r.status_code == 403
            assert "builds are disabled" in r.json()["detail"]
    finally:
        disabled.stop()
    admin = AdminServer(settings(tmp_path, [roots]))
    try:
        with httpx.Client(base_url=admin.url, headers=AUTH) as c:
            forbidden = {
                "outside": str(outside),
                "dot-dot": str(roots / "datasets" / ".." / ".." / "elsewhere" / "pick"),
                "symlink": str(roots / "escape"),
            }
            for case, path in forbidden.items():
                r = c.post("/v1/checkpoint-dbs/pick/builds", json=body | {"dataset": path})
                assert r.status_code == 403, (case, r.text)
                assert "outside the build roots" in r.json()["detail"]
            r = c.post("/v1/checkpoint-dbs/pick/builds", json=body | {"policy": str(TINY_POLICY)})
            assert r.status_code == 403, r.text
            invalid = {
                "relative": body | {"dataset": "datasets/pick"},
                "missing": body | {"dataset": str(roots / "datasets" / "nope")},
                "manual without annotations": body | {"keyframes": "manual"},
                "annotations without manual": body | {"annotations": str(roots / "annotations.json")},
                "unknown keyframes": body | {"keyframes": "vlm"},
                "unknown field": body | {"threads": 64},
                "alias like a version": body | {"alias": "a" * 64},
                "annotations not a file": body
                | {"keyframes": "manual", "annotations": str(roots / "datasets")},
            }
            for case, b in invalid.items():
                r = c.post("/v1/checkpoint-dbs/pick/builds", json=b)
                assert r.status_code == 422, (case, r.text)
            r = c.post("/v1/checkpoint-dbs/pick/builds", json=body | {"dataset": "datasets/pick"})
            assert "absolute path" in r.json()["detail"]
            assert c.post("/v1/checkpoint-dbs/bad name/builds", json=body).status_code == 422
            assert c.get("/v1/jobs").json() == {"jobs": []}
    finally:
        admin.stop()


def test_failing_build_is_reported_and_changes_nothing(tmp_path, roots):
    write_tiny_dataset(roots / "datasets" / "still", gripper_moves=False)
    existing = db_files(make_db(read_spec(TINY_POLICY).digest, feature_dim=16), tmp_path / "db")
    admin = AdminServer(settings(tmp_path, [roots]))
    try:
        with httpx.Client(base_url=admin.url, headers=AUTH) as c:
            r = c.post(
                "/v1/checkpoint-dbs/pick/versions",
                files=[("files", (n, d, "application/octet-stream")) for n, d in existing.items()],
                data={"alias": "production"},
            )
            assert r.status_code == 201, r.text
            before = r.json()["version"]
            body = {
                "dataset": str(roots / "datasets" / "still"),
                "policy": str(roots / "policies" / "tiny"),
                "gripper_dim": GRIPPER,
                "alias": "production",
            }
            failing = {
                "no keyframes": (body, "heuristic found fewer than 2"),
                "gripper out of range": (body | {"gripper_dim": 7}, "gripper_dim 7 out of range"),
                "not a dataset": (body | {"dataset": str(roots / "policies")}, "not a LeRobot dataset"),
            }
            for case, (b, expected) in failing.items():
                r = c.post("/v1/checkpoint-dbs/pick/builds", json=b)
                assert r.status_code == 202, (case, r.text)
                job = wait_done(c, r.headers["location"])
                assert job["status"] == "failed", (case, job)
                assert expected in job["message"], (case, job)
                assert job["version"] is None
                assert "Traceback" not in job["message"]
            versions = c.get("/v1/checkpoint-dbs/pick/versions").json()["versions"]
            assert [v["version"] for v in versions] == [before]
            assert c.get("/v1/checkpoint-dbs/pick/versions/production").json()["version"] == before
    finally:
        admin.stop()


def test_jobs_unfinished_at_a_restart_are_marked_failed(tmp_path, roots):
    s = settings(tmp_path, [roots])
    jobs = JobStore(s.data_dir)
    running = jobs.create("checkpoint-db-build", "checkpoint-dbs", "pick", {"dataset": "/d"})
    jobs.progress(running.id, "slot features", 4, 10)
    queued = jobs.create("checkpoint-db-build", "checkpoint-dbs", "pick", {"dataset": "/d"})
    jobs.close()
    admin = AdminServer(s)
    try:
        with httpx.Client(base_url=admin.url) as c:
            for job_id in (running.id, queued.id):
                job = c.get(f"/v1/jobs/{job_id}").json()
                assert job["status"] == "failed"
                assert job["message"] == LOST
            job = c.get(f"/v1/jobs/{running.id}").json()
            assert job["stage"] == "slot features"
            assert job["progress"] == {"done": 4, "total": 10, "fraction": 0.4}
    finally:
        admin.stop()


def test_stopping_the_admin_never_leaves_a_build_running(tmp_path, roots):
    s = settings(tmp_path, [roots])
    body = {
        "dataset": str(roots / "datasets" / "pick"),
        "policy": str(roots / "policies" / "tiny"),
        "gripper_dim": GRIPPER,
    }
    admin = AdminServer(s)
    try:
        with httpx.Client(base_url=admin.url, headers=AUTH) as c:
            job_ids = [c.post("/v1/checkpoint-dbs/pick/builds", json=body).json()["id"] for _ in range(2)]
    finally:
        admin.stop()  # a running build stops at its next episode, the queued one is dropped
    assert not admin.thread.is_alive()
    restarted = AdminServer(s)
    try:
        with httpx.Client(base_url=restarted.url) as c:
            for job_id in job_ids:
                job = c.get(f"/v1/jobs/{job_id}").json()
                assert job["status"] in ("succeeded", "failed"), job
                if job["status"] == "failed":
                    assert "shutting down" in job["message"] or "stopped" in job["message"], job
    finally:
        restarted.stop()
