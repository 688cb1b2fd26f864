"""Calibrating a fleet from the admin: episodes run through a real safeguard (gRPC on port 0,
artifacts from the admin), close into the history (real Redis, or the memory store shared with
the admin), are labelled over REST, and a calibration job computes a new version that the
safeguard then opens sessions with. The job's calibration equals what `rewind calibrate`
computes from rollout records of the same episodes (TIDE pooled and the detector suite); bad
requests are refused with 4xx and create nothing."""

from __future__ import annotations

import asyncio
import contextlib
import csv
import dataclasses
import io
import math
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
from admin_helpers import AdminServer
from svc_helpers import TINY_POLICY, cal_files, db_files

from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from rewind.cli import main as rewind_main
from rewind.conformal import Calibration, CalibrationMode, suite_calibration
from rewind.detectors import Detector, DetectorSet, DetectorThreshold, SuiteRecord, calibrate_suite
from rewind.policies.rollout import ExecutionMode, RolloutMeta, RolloutRecord, read_rollouts, write_rollout
from rewind.policies.spec import read_spec
from rewind.safeguard import piper_gripper_dims
from rewind.templates import CheckpointDB, normalize_rows
from rewind.tide import TideSettings, tide_series
from services.admin.settings import AdminSettings
from services.common.channel import aio_channel
from services.common.tensors import decode_tensor, encode_tensor
from services.safeguard.server import create_server
from services.safeguard.settings import SafeguardSettings
from services.safeguard.store import Commit, MemorySessionStore

TOKEN = "fleet-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SPEC = read_spec(TINY_POLICY)
K, D, FD = SPEC.chunk_size, SPEC.action_size, SPEC.feature_dim
HZ = [sg_pb2.ConfigOverride(key="control_hz", number_value=SPEC.control_hz)]


def placeholder(ema: float, *, suite: bool = False) -> Calibration:
    """What monitor sessions (or never-alarming guard sessions) open with: thresholds +inf (a
    suite: every detector, the scene's in the world frame)."""
    dets = None
    if suite:
        dets = DetectorSet(
            tuple(DetectorThreshold(d, math.inf, 0.01, 1, 0.01) for d in Detector), alpha_total=0.03,
            control_hz=SPEC.control_hz, scene_frame="world",
        )  # fmt: skip
    return Calibration(
        mode=CalibrationMode.POOLED, alpha=0.01, n_scores=0, threshold=math.inf, trim=0,
        tide=TideSettings(action_scale=SPEC.action_scale, ema=ema), chunk_size=K,
        policy_digest=SPEC.digest, detectors=dets,
    )  # fmt: skip


def make_db() -> CheckpointDB:
    rng = np.random.default_rng(7)
    return CheckpointDB(
        slot_names=("reach", "grasp"), templates=normalize_rows(rng.normal(size=(2, FD))),
        policy_digest=SPEC.digest,
    )  # fmt: skip


def steps_of(db: CheckpointDB, seed: int, n: int, *, fail: bool = False) -> list[tuple[np.ndarray, ...]]:
    """(chunk (K, D), feature (d,), proprio (D,)) float32 per step: a noisy smooth plan whose
    features drift from one template to the other; ``fail`` breaks the plan halfway."""
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 6.0, D)
    out = []
    for t in range(n):
        times = (t + np.arange(K))[:, None] / 20.0
        chunk = np.sin(times + phase[None, :]) + rng.normal(0, 0.03, (K, D))
        if fail and t >= n // 2:
            chunk = chunk + rng.normal(0, 1.0, (K, D))
        w = t / n
        feature = (1 - w) * db.templates[0] + w * db.templates[1] + rng.normal(0, 0.15, FD)
        out.append((chunk.astype(np.float32), feature.astype(np.float32), chunk[0].astype(np.float32)))
    return out


def gripper_steps(db: CheckpointDB, seed: int, n: int, width: float) -> list[tuple[np.ndarray, ...]]:
    """`steps_of`'s episode with action index 2 as a gripper (opening in m): its command, the same
    in every chunk row, closes at steps 10..13 and then holds still; the measured opening follows
    it down to the object's ``width`` and stays there, with encoder noise."""
    rng = np.random.default_rng(seed + 1)

    def command(s: int) -> float:
        return 0.04 - 0.01 * min(max(s - 9, 0), 4)

    out = []
    for t, (chunk, feature, proprio) in enumerate(steps_of(db, seed, n)):
        chunk[:, 2] = [command(t + j) for j in range(K)]
        proprio[2] = max(command(t), width) + rng.normal(0, 2e-5)
        out.append((chunk, feature, proprio))
    return out


def scenes_of(seed: int, n: int, speed: float, *, missing: tuple[int, ...] = ()) -> list[np.ndarray | None]:
    """(6,) float32 per step, two object points in the world frame (m): one still, with a
    tracker's noise, the other carried at ``speed`` (m per step) over steps 12..21; None at the
    steps in ``missing`` (the tracker lost the objects)."""
    rng = np.random.default_rng(seed + 2)
    out: list[np.ndarray | None] = []
    for t in range(n):
        still = np.array([0.4, 0.1, 0.02]) + rng.normal(0, 5e-4, 3)
        carried = np.array([0.3 + speed * min(max(t - 11, 0), 10), -0.1, 0.02 + 0.5 * speed * (12 <= t < 22)])
        out.append(None if t in missing else np.concatenate([still, carried]).astype(np.float32))
    return out


@dataclass
class Fleet:
    admin: AdminServer
    http: httpx.AsyncClient
    stub: sg_grpc.SafeguardServiceStub


async def upload(c: httpx.AsyncClient, kind: str, name: str, files: dict[str, bytes], alias: str) -> str:
    parts = [("files", (k, v, "application/octet-stream")) for k, v in files.items()]
    r = await c.post(f"/v1/{kind}/{name}/versions", files=parts, data={"alias": alias}, headers=AUTH)
    assert r.status_code == 201, r.text
    return str(r.json()["version"])


async def run_episode(
    stub: sg_grpc.SafeguardServiceStub,
    steps: list[tuple[np.ndarray, ...]],
    *,
    calibration: str,
    mode: int,
    overrides: tuple[sg_pb2.ConfigOverride, ...] = (),
    scenes: list[np.ndarray | None] | None = None,
) -> tuple[str, np.ndarray]:
    """One closed session over ``steps`` (Evaluate; with ``scenes``, each step's scene where it is
    not None); returns its id and the executed actions."""
    opened = await stub.OpenSession(
        sg_pb2.OpenSessionRequest(
            robot_id="arm-1", policy_id="tiny", checkpoint_db="db", calibration=calibration, mode=mode,
            config_overrides=[*HZ, *overrides],
        )
    )  # fmt: skip
    actions = []
    for t, (chunk, feature, proprio) in enumerate(steps):
        req = sg_pb2.EvaluateRequest(
            session_id=opened.session_id, step_index=t, chunk=encode_tensor(chunk),
            feature=encode_tensor(feature), proprio=encode_tensor(proprio),
        )  # fmt: skip
        scene = None if scenes is None else scenes[t]
        if scene is not None:
            req.scene.CopyFrom(encode_tensor(scene))
        r = await stub.Evaluate(req)
        actions.append(decode_tensor(r.decision.action))
    await stub.CloseSession(sg_pb2.CloseSessionRequest(session_id=opened.session_id))
    return opened.session_id, np.stack(actions).astype(np.float32)


def record(
    index: int, steps: list[tuple[np.ndarray, ...]], actions: np.ndarray, success: bool
) -> RolloutRecord:
    """The rollout record a recording client writes for the same episode."""
    n = len(steps)
    meta = RolloutMeta(
        episode_index=index, task="fleet", seed=index, success=success, policy_id="tiny",
        policy_digest=SPEC.digest, mode=ExecutionMode.ENSEMBLE, n_execute=1, control_hz=SPEC.control_hz,
        steps=n,
    )  # fmt: skip
    return RolloutRecord(
        meta=meta, chunks=np.stack([s[0] for s in steps]), features=np.stack([s[1] for s in steps]),
        actions=actions, positions=np.stack([s[2] for s in steps]), phases=np.full(n, -1, np.int64),
        queried=np.ones(n, bool),
    )  # fmt: skip


async def wait_job(c: httpx.AsyncClient, location: str) -> dict:
    while True:  # bounded by pytest-timeout; the job advances on the admin's worker
        job = (await c.get(location)).json()
        if job["status"] in ("succeeded", "failed"):
            return job
        await asyncio.sleep(0.05)


async def start_job(c: httpx.AsyncClient, body: dict) -> tuple[dict, dict]:
    """POST a calibration build of ``fleet`` (202 expected); (the accepted job, the finished job)."""
    r = await c.post("/v1/calibrations/fleet/builds", json=body, headers=AUTH)
    assert r.status_code == 202, r.text
    return r.json(), await wait_job(c, r.headers["location"])


async def calibration_file(c: httpx.AsyncClient, version: str) -> Calibration:
    r = await c.get(f"/v1/calibrations/fleet/versions/{version}/files/calibration.json")
    assert r.status_code == 200
    return Calibration.from_json(r.text)


@contextlib.asynccontextmanager
async def servers(
    tmp_path: Path, *, store: MemorySessionStore | None = None, redis_url: str | None = None
) -> AsyncIterator[Fleet]:
    """An admin and a safeguard on one session store (Redis at ``redis_url``, else ``store`` in
    process), the checkpoint DB ``db`` uploaded as production."""
    if redis_url is not None:
        admin = AdminServer(AdminSettings(data_dir=tmp_path / "admin", state_url=redis_url, auth_token=TOKEN))
        state_url = redis_url
    else:
        assert store is not None
        admin = AdminServer(AdminSettings(data_dir=tmp_path / "admin", auth_token=TOKEN), session_store=store)
        state_url = "memory://"
    # These tests compare calibrations, not deadlines (tests/services/safeguard's hardening tests
    # hold on a late store): a Redis reply later than the default 0.25 s, as under a loaded CI
    # host with the admin in this process, must not turn a close into UNAVAILABLE here.
    settings = SafeguardSettings(
        port=0, admin_url=admin.url, admin_token=TOKEN, state_url=state_url, store_timeout_s=5.0
    )
    sg = create_server(settings, store=store)
    await sg.start()
    try:
        async with aio_channel(sg.address) as ch, httpx.AsyncClient(base_url=admin.url, timeout=60) as c:
            await upload(c, "checkpoint-dbs", "db", db_files(make_db(), tmp_path / "db"), "production")
            yield Fleet(admin, c, sg_grpc.SafeguardServiceStub(ch))
    finally:
        await sg.stop(0)
        admin.stop()


@pytest.fixture(params=["redis", "memory"])
async def fleet(request, tmp_path: Path):
    if request.param == "redis":
        async with servers(tmp_path, redis_url=request.getfixturevalue("redis_server").url) as f:
            yield f
    else:
        async with servers(tmp_path, store=MemorySessionStore(ttl_s=600, trace_length=18_000)) as f:
            yield f


async def test_fleet_calibration_equals_rewind_calibrate(fleet: Fleet, tmp_path: Path) -> None:
    c, stub = fleet.http, fleet.stub
    db = make_db()
    await upload(c, "calibrations", "fleet", cal_files(placeholder(0.9)), "monitor")
    rollouts = tmp_path / "rollouts"
    ids, n_ok = [], 0
    for i in range(12):
        fail = i in (3, 8)
        steps = steps_of(db, 100 + i, 40, fail=fail)
        sid, actions = await run_episode(stub, steps, calibration="fleet@monitor", mode=2)
        label = "failure" if fail else "success"
        r = await c.put(f"/v1/sessions/history/{sid}/label", json={"label": label}, headers=AUTH)
        assert r.status_code == 200, r.text
        ids.append(sid)
        # The successes numbered in session order: the CLI's source_episodes are then the
        # job's (positions among the sessions it calibrated on).
        write_rollout(rollouts, record(100 + i if fail else n_ok, steps, actions, not fail))
        n_ok += not fail

    # The trace keeps every step, raw: TIDE as the session alarmed on it.
    ep = (await c.get(f"/v1/sessions/history/{ids[0]}")).json()
    assert ep["trace"]["step_index"] == list(range(40))
    assert ep["trace"]["tide"][0] is None
    assert all(isinstance(x, float) for x in ep["trace"]["tide"][1:])

    before = (await c.get("/v1/calibrations/fleet/versions")).json()["versions"]
    accepted, job = await start_job(
        c, {"sessions": ids, "mode": "pooled", "alpha": 0.01, "trim": 5, "alias": "production"}
    )
    assert accepted["kind"] == "calibration-build"
    assert accepted["request"]["failures_reported"] == [ids[3], ids[8]]
    assert job["status"] == "succeeded", job
    assert "from 10 successful session(s)" in job["message"]
    assert "2 labelled failure(s) reported, not used" in job["message"]
    after = (await c.get("/v1/calibrations/fleet/versions")).json()["versions"]
    assert len(after) == len(before) + 1  # a new version; the placeholder is still there
    assert {v["version"] for v in before} < {v["version"] for v in after}
    fleet_cal = await calibration_file(c, job["version"])

    # The same episodes, offline: rollout records through `rewind calibrate`.
    out = tmp_path / "offline"
    argv = ["calibrate", "--rollouts", str(rollouts), "--policy", str(TINY_POLICY), "--alpha", "0.01",
            "--trim", "5", "--ema", "0.9", "--modes", "pooled", "--out", str(out)]  # fmt: skip
    assert rewind_main(argv) == 0
    offline = Calibration.load(out / "pooled.json")
    assert offline.n_scores == fleet_cal.n_scores == 10 * (40 - 10)
    assert fleet_cal == offline  # every field: threshold, scores, statistic, source episodes
    assert math.isfinite(fleet_cal.threshold)

    # The safeguard opens a guarded session with it, by alias, exactly like an uploaded one.
    opened = await stub.OpenSession(
        sg_pb2.OpenSessionRequest(
            robot_id="arm-2", checkpoint_db="db", calibration="fleet@production", mode=1, config_overrides=HZ
        )
    )
    assert opened.calibration.version == job["version"]

    # By filter, episode_max: the same successes; a second new version, the first one kept.
    _, job2 = await start_job(
        c, {"filter": {"robot_id": "arm-1"}, "mode": "episode_max", "alpha": 0.1, "trim": 5}
    )
    assert job2["status"] == "succeeded", job2
    assert job2["version"] != job["version"]
    per_episode = await calibration_file(c, job2["version"])
    assert per_episode.mode is CalibrationMode.EPISODE_MAX
    assert per_episode.n_scores == 10
    assert sorted(per_episode.scores) == sorted(max(s) for s in np.split(np.asarray(offline.scores), 10))
    assert (await c.get("/v1/calibrations/fleet/versions/production")).json()["version"] == job["version"]

    # time_varying (FAIL-Detect's band) from the same sessions equals the CLI's too.
    _, job3 = await start_job(c, {"sessions": ids, "mode": "time_varying", "alpha": 0.2, "trim": 5})
    assert job3["status"] == "succeeded", job3
    argv = ["calibrate", "--rollouts", str(rollouts), "--policy", str(TINY_POLICY), "--alpha", "0.2",
            "--trim", "5", "--ema", "0.9", "--modes", "time_varying", "--out", str(tmp_path / "band")]  # fmt: skip
    assert rewind_main(argv) == 0
    assert await calibration_file(c, job3["version"]) == Calibration.load(
        tmp_path / "band" / "time_varying.json"
    )


async def test_fleet_suite_calibration_equals_rewind_calibrate_detectors(
    fleet: Fleet, tmp_path: Path
) -> None:
    """Guarded sessions under a suite that never alarms compute all three scores; the job's
    suite equals `rewind calibrate --detectors` on the same episodes."""
    c, stub = fleet.http, fleet.stub
    db = make_db()
    await upload(c, "calibrations", "fleet", cal_files(placeholder(0.98, suite=True)), "watch")
    rollouts = tmp_path / "rollouts"
    ids = []
    for i in range(10):
        steps = steps_of(db, 300 + i, 40)
        sid, actions = await run_episode(stub, steps, calibration="fleet@watch", mode=1)
        assert (
            await c.put(f"/v1/sessions/history/{sid}/label", json={"label": "success"}, headers=AUTH)
        ).status_code == 200
        ids.append(sid)
        write_rollout(rollouts, record(i, steps, actions, True))
    _, job = await start_job(
        c, {"sessions": ids, "detectors": ["tide", "progress", "change"], "alpha_total": 0.3, "trim": 5}
    )
    assert job["status"] == "succeeded", job
    fleet_cal = await calibration_file(c, job["version"])

    db.save(tmp_path / "dbdir")
    out = tmp_path / "offline"
    argv = ["calibrate", "--rollouts", str(rollouts), "--policy", str(TINY_POLICY), "--trim", "5",
            "--detectors", "tide,progress,change", "--db", str(tmp_path / "dbdir"), "--alpha-total", "0.3",
            "--out", str(out)]  # fmt: skip
    assert rewind_main(argv) == 0
    offline = Calibration.load(out / "detectors.json")
    assert fleet_cal.detectors is not None
    assert offline.detectors is not None
    assert [e.n_scores for e in fleet_cal.detectors.entries] == [10, 10, 10]
    assert fleet_cal == offline
    # This policy's actions have no gripper (3 values), so the traces hold no grip score: a suite
    # asking for it fails with the reason, and stores nothing.
    _, job = await start_job(
        c, {"sessions": ids, "detectors": ["progress", "grip"], "alpha_total": 0.3, "trim": 5}
    )
    assert job["status"] == "failed", job
    assert "no grip score" in job["message"], job


async def test_fleet_suite_calibration_with_the_hold_score_equals_the_offline_suite(
    fleet: Fleet, tmp_path: Path
) -> None:
    """Sessions whose action index 2 is a gripper (``gripper_dims=2``) that closes on objects of
    10 widths keep the hold score in their trace; a job with ``hold`` bounds it as the offline
    suite calibration (`calibrate_suite`, what `rewind calibrate --detectors` runs) does from the
    rollout records of the same episodes, with the same gripper."""
    c, stub = fleet.http, fleet.stub
    db = make_db()
    pinned = placeholder(0.98, suite=True)
    await upload(c, "calibrations", "fleet", cal_files(pinned), "watch")
    grip = (sg_pb2.ConfigOverride(key="gripper_dims", string_value="2"),)
    rollouts = tmp_path / "rollouts"
    ids = []
    for i in range(10):
        steps = gripper_steps(db, 700 + i, 40, width=0.02 + 0.001 * i)
        sid, actions = await run_episode(stub, steps, calibration="fleet@watch", mode=1, overrides=grip)
        assert (
            await c.put(f"/v1/sessions/history/{sid}/label", json={"label": "success"}, headers=AUTH)
        ).status_code == 200
        ids.append(sid)
        write_rollout(rollouts, record(i, steps, actions, True))
    # The history shows the hold score per step: NaN (null) while the gripper gate is closed.
    trace = (await c.get(f"/v1/sessions/history/{ids[0]}")).json()["trace"]
    closed = [t for t, h in enumerate(trace["hold_score"]) if h is None]
    assert closed == list(range(10, 18))  # the command moved at 10..13; the gate opens 4 steps on
    assert trace["hold_score"][20] == pytest.approx(-0.02, abs=1e-4)
    assert [t for t, g in enumerate(trace["grip_score"]) if g is None] == [0, *closed]

    names = ["progress", "change", "grip", "hold"]
    _, job = await start_job(c, {"sessions": ids, "detectors": names, "alpha_total": 0.4, "trim": 5})
    assert job["status"] == "succeeded", job
    fleet_cal = await calibration_file(c, job["version"])

    records = sorted(read_rollouts(rollouts), key=lambda r: r.meta.episode_index)
    recs = [
        SuiteRecord(tide_series(r.chunks, pinned.tide), r.features, r.positions, r.actions) for r in records
    ]
    dset, tide_thr = calibrate_suite(
        recs, db.templates, names, alpha_total=0.4, trim=5, control_hz=SPEC.control_hz, gripper_dims=(2,)
    )
    offline = suite_calibration(
        dset, tide_thr, trim=5, tide=pinned.tide, chunk_size=K, policy_digest=SPEC.digest,
        source_episodes=[r.meta.episode_index for r in records],
    )  # fmt: skip
    assert fleet_cal.detectors is not None
    assert offline.detectors is not None
    assert fleet_cal.detectors.names == tuple(names)
    assert [e.n_scores for e in fleet_cal.detectors.entries] == [10, 10, 10, 10]
    hold = fleet_cal.detectors.threshold(Detector.HOLD)
    assert hold == offline.detectors.threshold(Detector.HOLD)
    assert -0.0201 < hold < -0.0199  # the narrowest object's hold bounds the others
    assert fleet_cal == offline

    # A success of a session without the gripper override measured no gripper: one bound cannot
    # pool it with these, for the detectors (TIDE alone does not depend on the gripper).
    plain, _ = await run_episode(
        stub, gripper_steps(db, 720, 40, width=0.02), calibration="fleet@watch", mode=1
    )
    assert (
        await c.put(f"/v1/sessions/history/{plain}/label", json={"label": "success"}, headers=AUTH)
    ).status_code == 200
    r = await c.post(
        "/v1/calibrations/fleet/builds",
        json={"sessions": [*ids, plain], "detectors": names, "alpha_total": 0.4, "trim": 5}, headers=AUTH,
    )  # fmt: skip
    assert r.status_code == 422, r.text
    for words in ("different statistics", "gripper_dims 2", "gripper_dims default"):
        assert words in r.text, r.text


async def test_fleet_suite_calibration_with_the_scene_score_equals_the_offline_suite(
    fleet: Fleet, tmp_path: Path
) -> None:
    """Monitor sessions pinned to a suite with the scene detector (frame world) send each step's
    scene, two tracked objects, one carried at a speed that differs per episode, and keep the
    scene score in their trace; a job with ``scene`` bounds it as the offline suite calibration
    (`calibrate_suite`, what `rewind calibrate --detectors` runs) does from the same episodes'
    scenes. Requests that give no frame, an unknown one, one other than the sessions' suite, or
    a frame without the scene detector are refused (422, no job)."""
    c, stub = fleet.http, fleet.stub
    db = make_db()
    pinned = placeholder(0.98, suite=True)
    await upload(c, "calibrations", "fleet", cal_files(pinned), "watch")
    rollouts = tmp_path / "rollouts"
    ids, all_scenes = [], []
    for i in range(10):
        steps = steps_of(db, 900 + i, 40)
        scenes = scenes_of(900 + i, 40, 0.005 + 0.001 * i, missing=(30,) if i == 0 else ())
        sid, actions = await run_episode(stub, steps, calibration="fleet@watch", mode=2, scenes=scenes)
        assert (
            await c.put(f"/v1/sessions/history/{sid}/label", json={"label": "success"}, headers=AUTH)
        ).status_code == 200
        ids.append(sid)
        all_scenes.append(np.stack([np.full(6, np.nan, np.float32) if x is None else x for x in scenes]))
        write_rollout(rollouts, record(i, steps, actions, True))
    # The history shows the scene score per step: NaN (null) without this and the previous scene.
    trace = (await c.get(f"/v1/sessions/history/{ids[0]}")).json()["trace"]
    assert [t for t, v in enumerate(trace["scene_score"]) if v is None] == [0, 30, 31]
    assert trace["scene_score"][15] == pytest.approx(np.hypot(0.005, 0.0025), abs=2e-3)
    assert max(v for v in trace["scene_score"][22:] if v is not None) < 0.003  # the still object
    r = await c.get(f"/v1/sessions/history/{ids[0]}/trace", params={"format": "csv"})
    rows = list(csv.DictReader(io.StringIO(r.text)))
    flat = [float(row["scene_score"]) for row in rows[14:17]]
    assert flat == pytest.approx(trace["scene_score"][14:17])

    names = ["progress", "change", "scene"]
    body = {"sessions": ids, "detectors": names, "alpha_total": 0.3, "trim": 5, "scene_frame": "world"}
    jobs_before = (await c.get("/v1/jobs")).json()["jobs"]

    async def refused(changes: dict, words: str) -> None:
        r = await c.post("/v1/calibrations/fleet/builds", json={**body, **changes}, headers=AUTH)
        assert r.status_code == 422, r.text
        assert words in r.text, r.text

    await refused({"scene_frame": None}, "the scene detector needs scene_frame")
    await refused({"scene_frame": "camera"}, "scene_frame")
    await refused({"scene_frame": ""}, "scene_frame")
    await refused({"scene_frame": 3}, "scene_frame")
    await refused({"scene_frame": "objects"}, "pinned a scene detector calibrated in another frame")
    await refused({"detectors": ["progress", "change"]}, "scene_frame goes with the scene detector")
    bare = {k: v for k, v in body.items() if k not in ("detectors", "alpha_total")}
    r = await c.post("/v1/calibrations/fleet/builds", json={**bare, "alpha": 0.3}, headers=AUTH)
    assert r.status_code == 422, r.text
    assert "scene_frame goes with the scene detector" in r.text
    assert (await c.get("/v1/jobs")).json()["jobs"] == jobs_before  # no job was created

    accepted, job = await start_job(c, body)
    assert accepted["request"]["scene_frame"] == "world"
    assert job["status"] == "succeeded", job
    fleet_cal = await calibration_file(c, job["version"])

    records = sorted(read_rollouts(rollouts), key=lambda r: r.meta.episode_index)
    recs = [
        SuiteRecord(tide_series(r.chunks, pinned.tide), r.features, r.positions, r.actions, scenes=sc)
        for r, sc in zip(records, all_scenes, strict=True)
    ]
    dset, tide_thr = calibrate_suite(
        recs, db.templates, names, alpha_total=0.3, trim=5, control_hz=SPEC.control_hz,
        gripper_dims=piper_gripper_dims(D), scene_frame="world",
    )  # fmt: skip
    offline = suite_calibration(
        dset, tide_thr, trim=5, tide=pinned.tide, chunk_size=K, policy_digest=SPEC.digest,
        source_episodes=[r.meta.episode_index for r in records],
    )  # fmt: skip
    assert fleet_cal.detectors is not None
    assert offline.detectors is not None
    assert fleet_cal.detectors.names == tuple(names)
    assert fleet_cal.detectors.scene_frame == "world"
    assert [e.n_scores for e in fleet_cal.detectors.entries] == [10, 10, 10]
    scene = fleet_cal.detectors.threshold(Detector.SCENE)
    assert scene == offline.detectors.threshold(Detector.SCENE)
    assert 0.009 < scene < 0.02  # the fastest carry (1.4 cm a step, lifted as it goes) bounds it
    assert fleet_cal == offline


async def test_monitor_sessions_calibrate_the_detector_suite_as_rewind_calibrate_detectors(
    fleet: Fleet, tmp_path: Path
) -> None:
    """Monitor-mode sessions under the placeholder (TIDE only, never alarms: what `rewind calibrate
    --placeholder` writes) score the whole suite; labelled over REST, their suite calibration job
    equals `rewind calibrate --detectors progress,change` on the same episodes."""
    c, stub = fleet.http, fleet.stub
    db = make_db()
    await upload(c, "calibrations", "fleet", cal_files(placeholder(0.9)), "monitor")
    rollouts = tmp_path / "rollouts"
    ids, n_ok = [], 0
    for i in range(11):
        fail = i == 4
        steps = steps_of(db, 500 + i, 40, fail=fail)
        sid, actions = await run_episode(stub, steps, calibration="fleet@monitor", mode=2)
        label = "failure" if fail else "success"
        assert (
            await c.put(f"/v1/sessions/history/{sid}/label", json={"label": label}, headers=AUTH)
        ).status_code == 200
        ids.append(sid)
        write_rollout(rollouts, record(500 + i if fail else n_ok, steps, actions, not fail))
        n_ok += not fail
    # The trace holds the progress clock and the change score on every step, as a guard's does.
    trace = (await c.get(f"/v1/sessions/history/{ids[0]}")).json()["trace"]
    assert all(isinstance(x, float) for x in trace["progress_s"])
    assert trace["change_score"][0] is None
    assert all(isinstance(x, float) for x in trace["change_score"][1:])
    assert set(trace["kind"]) == {"ACT"}

    accepted, job = await start_job(
        c, {"sessions": ids, "detectors": ["progress", "change"], "alpha_total": 0.3, "trim": 5}
    )
    assert accepted["request"]["left_out"] == []
    assert accepted["request"]["failures_reported"] == [ids[4]]
    assert job["status"] == "succeeded", job
    fleet_cal = await calibration_file(c, job["version"])

    db.save(tmp_path / "dbdir")
    out = tmp_path / "offline"
    argv = ["calibrate", "--rollouts", str(rollouts), "--policy", str(TINY_POLICY), "--trim", "5",
            "--detectors", "progress,change", "--db", str(tmp_path / "dbdir"), "--alpha-total", "0.3",
            "--ema", "0.9", "--out", str(out)]  # fmt: skip
    assert rewind_main(argv) == 0
    offline = Calibration.load(out / "detectors.json")
    assert fleet_cal.detectors is not None
    assert fleet_cal.detectors.names == ("progress", "change")
    assert [e.n_scores for e in fleet_cal.detectors.entries] == [10, 10]
    assert all(math.isfinite(e.threshold) and e.threshold > 0 for e in fleet_cal.detectors.entries)
    assert fleet_cal == offline


async def test_bad_calibration_requests_are_refused_and_change_nothing(fleet: Fleet) -> None:
    c, stub = fleet.http, fleet.stub
    db = make_db()
    await upload(c, "calibrations", "fleet", cal_files(placeholder(0.9)), "monitor")
    await upload(c, "calibrations", "other", cal_files(placeholder(0.5)), "monitor")
    good, bad, unlabelled, other = [], [], [], []
    for i in range(3):
        good.append((await run_episode(stub, steps_of(db, i, 40), calibration="fleet@monitor", mode=2))[0])
    bad.append(
        (await run_episode(stub, steps_of(db, 9, 40, fail=True), calibration="fleet@monitor", mode=2))[0]
    )
    unlabelled.append((await run_episode(stub, steps_of(db, 10, 40), calibration="fleet@monitor", mode=2))[0])
    other.append((await run_episode(stub, steps_of(db, 11, 40), calibration="other@monitor", mode=2))[0])
    # A guarded session that intervened: a success, but not a plain rollout.
    await upload(
        c, "calibrations", "fleet", cal_files(dataclasses.replace(placeholder(0.9), threshold=1e-4)), "guard"
    )
    steps = steps_of(db, 12, 40, fail=True)
    guarded = (await run_episode(stub, steps, calibration="fleet@guard", mode=1))[0]
    for sid in [*good, *other, guarded]:
        await c.put(f"/v1/sessions/history/{sid}/label", json={"label": "success"}, headers=AUTH)
    await c.put(f"/v1/sessions/history/{bad[0]}/label", json={"label": "failure"}, headers=AUTH)
    versions = (await c.get("/v1/calibrations/fleet/versions")).json()
    url = "/v1/calibrations/fleet/builds"

    async def refused(body: dict, status: int, words: str, headers: dict = AUTH) -> None:
        r = await c.post(url, json=body, headers=headers)
        assert r.status_code == status, r.text
        assert words in r.text, r.text

    ok = {"sessions": good, "mode": "pooled", "alpha": 0.05, "trim": 5}
    await refused(ok, 401, "bearer", headers={})
    await refused({**ok, "sessions": [*good, "nope"]}, 422, "no completed session ['nope']")
    await refused({**ok, "sessions": [*good, unlabelled[0]]}, 422, "not labelled")
    await refused({**ok, "sessions": bad}, 422, "no labelled success")
    await refused({**ok, "sessions": [*good, *other]}, 422, "different statistics")
    await refused({**ok, "alpha": 0.001}, 422, "too few labelled successes for alpha 0.001")
    await refused({**ok, "mode": "episode_max"}, 422, "too few labelled successes")
    await refused({**ok, "filter": {"robot_id": "arm-1"}}, 422, "exactly one of sessions")
    await refused({"mode": "pooled"}, 422, "exactly one of sessions")
    await refused({**ok, "sessions": [good[0], good[0]]}, 422, "distinct")
    await refused({**ok, "detectors": ["tide"]}, 422, "leave out mode and alpha")
    await refused({"sessions": good, "alpha_total": 0.1}, 422, "alpha_total goes with detectors")
    await refused({"sessions": good, "detectors": ["warp"]}, 422, "detectors")
    await refused({"sessions": good, "detectors": ["progress", "hold", "warp"]}, 422, "detectors")
    await refused({"sessions": good, "detectors": ["progress", "scene"]}, 422, "needs scene_frame")
    await refused(
        {"sessions": good, "detectors": ["scene"], "scene_frame": "camera"}, 422, "scene_frame"
    )  # fmt: skip
    await refused({**ok, "scene_frame": "world"}, 422, "scene_frame goes with the scene detector")
    await refused({**ok, "alpha": 1.5}, 422, "alpha")
    await refused({**ok, "alias": "a" * 64}, 422, "alias")
    await refused({**ok, "extra": 1}, 422, "extra")
    await refused(
        {"filter": {"robot_id": "nobody"}, "mode": "pooled", "alpha": 0.05},
        422,
        "matches no completed session",
    )
    r = await c.post("/v1/calibrations/bad name/builds", json=ok, headers=AUTH)
    assert r.status_code in (404, 422)
    assert (await c.get("/v1/jobs")).json()["jobs"] == []  # no job was created
    assert (await c.get("/v1/calibrations/fleet/versions")).json() == versions  # nothing stored
    # A first refusal leaves everything usable: the same request, corrected, succeeds; the
    # session that intervened is left out, and the job says why.
    accepted, job = await start_job(c, {**ok, "sessions": [*good, guarded]})
    assert accepted["request"]["sessions"] == good
    [left] = accepted["request"]["left_out"]
    assert left["session_id"] == guarded
    assert "not a plain rollout" in left["why"]
    assert job["status"] == "succeeded", job
    assert "from 3 successful session(s); 1 left out" in job["message"]
    # These sessions pinned a calibration without the scene detector, so none scored a scene:
    # a scene job is accepted (the frame is valid) and fails, storing nothing.
    n_versions = len((await c.get("/v1/calibrations/fleet/versions")).json()["versions"])
    _, job = await start_job(
        c, {"sessions": good, "detectors": ["scene"], "alpha_total": 0.5, "trim": 5, "scene_frame": "world"}
    )
    assert job["status"] == "failed", job
    assert "no scene score" in job["message"], job
    assert len((await c.get("/v1/calibrations/fleet/versions")).json()["versions"]) == n_versions


async def test_a_truncated_trace_is_left_out_and_the_job_fails_without_storing(tmp_path: Path) -> None:
    """A session longer than the trace length lost its first steps: not a whole episode, so it
    never calibrates (the job fails, saying why, and stores nothing)."""
    store = MemorySessionStore(ttl_s=600, trace_length=25)
    async with servers(tmp_path, store=store) as f:
        stub, c, db = f.stub, f.http, make_db()
        await upload(c, "calibrations", "fleet", cal_files(placeholder(0.9)), "monitor")
        sid, _ = await run_episode(stub, steps_of(db, 1, 40), calibration="fleet@monitor", mode=2)
        await c.put(f"/v1/sessions/history/{sid}/label", json={"label": "success"}, headers=AUTH)
        _, job = await start_job(c, {"sessions": [sid], "alpha": 0.1, "trim": 2})
        assert job["status"] == "failed"
        assert "holds the last 25 of 40 steps" in job["message"]
        assert len((await c.get("/v1/calibrations/fleet/versions")).json()["versions"]) == 1
        with pytest.raises(grpc.aio.AioRpcError):
            await stub.OpenSession(
                sg_pb2.OpenSessionRequest(robot_id="r", checkpoint_db="db", calibration="fleet", mode=1)
            )


async def test_a_monitor_trace_without_the_progress_clock_is_left_out_of_a_suite_job(tmp_path: Path) -> None:
    """A monitor session recorded by a safeguard that scored TIDE only (its trace has no progress
    clock) cannot calibrate the suite: the job leaves it out and says why; with nothing else left
    it fails and stores nothing. A TIDE job still takes it."""
    store = MemorySessionStore(ttl_s=600, trace_length=1000)
    async with servers(tmp_path, store=store) as f:
        stub, c, db = f.stub, f.http, make_db()
        version = await upload(c, "calibrations", "fleet", cal_files(placeholder(0.9)), "monitor")
        ids = [
            (await run_episode(stub, steps_of(db, 40 + i, 40), calibration="fleet@monitor", mode=2))[0]
            for i in range(3)
        ]
        # What a TIDE-only monitor session left in the history: the same meta, no slot scores.
        rec = await store.history(ids[0])
        old = dataclasses.replace(rec.meta, session_id="0" * 32)
        opened = await store.create(old, b"")
        at, summary = opened.version, opened.summary
        for e in await store.history_trace(ids[0]):
            summary = summary.after(failing=False, respawn=False, hold=False, tide=e.tide)
            legacy = dataclasses.replace(e, progress_s=math.nan, change=math.nan)
            at = await store.commit(old.session_id, Commit(at, 1, None, summary, e.step_index, legacy))
        await store.archive(old.session_id)
        for sid in [*ids, old.session_id]:
            r = await c.put(f"/v1/sessions/history/{sid}/label", json={"label": "success"}, headers=AUTH)
            assert r.status_code == 200, r.text
        suite = {"detectors": ["progress"], "alpha_total": 0.5, "trim": 5}
        _, job = await start_job(c, {**suite, "sessions": [*ids, old.session_id]})
        assert job["status"] == "succeeded", job
        assert "from 3 successful session(s)" in job["message"]
        assert f"left out {old.session_id}: its trace lacks the progress clock" in job["message"]
        _, job = await start_job(c, {**suite, "sessions": [old.session_id]})
        assert job["status"] == "failed"
        assert "lacks the progress clock" in job["message"]
        _, job = await start_job(c, {"sessions": [old.session_id], "alpha": 0.1, "trim": 5})
        assert job["status"] == "succeeded"
        versions = (await c.get("/v1/calibrations/fleet/versions")).json()["versions"]
        assert len(versions) == 3  # the placeholder and two jobs' versions; the failed one stored nothing
        assert version in {v["version"] for v in versions}
