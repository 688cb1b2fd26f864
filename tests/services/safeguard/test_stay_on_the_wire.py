"""Re-planning in place (``stay_when_open``) through the service: real gRPC on port 0 over the
memory store and a real Redis, a session opened with the override decides exactly as an
in-process core fed the same steps: the first disturbance with the gripper open is an ACT that
names its detector, the next within the window a respawn."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
from svc_helpers import cal_files, db_files, write_local

from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from rewind.api.v1 import types_pb2
from rewind.conformal import Calibration
from rewind.detectors import Detector, DetectorSet, DetectorThreshold
from rewind.safeguard import DecisionKind, SafeguardConfig, SafeguardSession
from rewind.templates import CheckpointDB
from rewind.tide import TideSettings
from services.common.artifacts import ArtifactKind
from services.common.channel import aio_channel
from services.common.tensors import encode_tensor
from services.safeguard.server import create_server
from services.safeguard.settings import SafeguardSettings

DIGEST = "5d" * 32
HZ = 10.0
FA = np.array([1.0, 0.0, 0.0], np.float32)
FB = np.array([0.0, 1.0, 0.0], np.float32)
OVERRIDES = {
    "control_hz": HZ, "peak_gap_s": 0.1, "gripper_dims": "2", "max_joint_speed_rad_s": 5.0,
    "max_gripper_speed_m_s": 1.0, "respawn_target": "ladder", "gripper_open_min_m": 0.04,
    "stay_when_open": "true",
}  # fmt: skip


def _artifacts(root):  # type: ignore[no-untyped-def]
    # The change score alone alarms (a feature turned by 90 degrees); the progress bound is long.
    dets = DetectorSet(
        (
            DetectorThreshold(Detector.PROGRESS, 100.0, 0.02, 40, 0.02),
            DetectorThreshold(Detector.CHANGE, 0.3, 0.02, 40, 0.02),
        ),
        0.04,
        control_hz=HZ,
        gate_steps=3,
    )
    cal = Calibration(
        "episode_max", 0.05, 40, 0.5, 0, TideSettings(np.ones(3, np.float32)), 4, DIGEST, detectors=dets
    )
    db = CheckpointDB(("a", "b"), np.eye(3, dtype=np.float32)[:2], DIGEST)
    write_local(root, ArtifactKind.CALIBRATION, "cal", cal_files(cal))
    write_local(root, ArtifactKind.CHECKPOINT_DB, "db", db_files(db, root / "_db_tmp"))
    return cal, db


# Quiet steps with the gripper open, a jump to FB, quiet, a jump back: (chunk, feature, proprio).
P = np.array([0.1, 0.1, 0.05], np.float32)
STEPS = [(np.tile(P, (4, 1)), f, P) for f in [FA] * 5 + [FB, FB, FA]]


def _request(sid: str, t: int) -> sg_pb2.EvaluateRequest:
    c, f, p = STEPS[t]
    return sg_pb2.EvaluateRequest(
        session_id=sid, step_index=t, chunk=encode_tensor(c), feature=encode_tensor(f), proprio=encode_tensor(p)
    )  # fmt: skip


@contextlib.asynccontextmanager
async def _serving(root, state_url: str):  # type: ignore[no-untyped-def]
    server = create_server(SafeguardSettings(port=0, artifacts_dir=root, state_url=state_url))
    await server.start()
    channel = aio_channel(server.address)
    try:
        yield sg_grpc.SafeguardServiceStub(channel)
    finally:
        await channel.close()
        await server.stop(0)


@pytest.mark.parametrize("store", ["memory", "redis"])
async def test_a_session_with_stay_when_open_re_plans_in_place_as_the_core_does(tmp_path, store, request):
    url = "memory://" if store == "memory" else request.getfixturevalue("redis_server").url
    cal, db = _artifacts(tmp_path)
    core = SafeguardSession(SafeguardConfig().with_overrides(OVERRIDES), cal, db)
    ref = [core.step(c, f, p) for c, f, p in STEPS]
    assert [d.kind for d in ref][5:] == [DecisionKind.ACT, DecisionKind.ACT, DecisionKind.RESPAWN]
    overrides = [sg_pb2.ConfigOverride(key=k, string_value=str(v)) for k, v in OVERRIDES.items()]
    async with _serving(tmp_path, url) as stub:
        req = sg_pb2.OpenSessionRequest(
            robot_id="arm", checkpoint_db="db", calibration="cal", mode=sg_pb2.SESSION_MODE_GUARD,
            config_overrides=overrides,
        )  # fmt: skip
        sid = (await stub.OpenSession(req)).session_id
        got = [(await stub.Evaluate(_request(sid, t))).decision for t in range(len(STEPS))]
    assert [d.kind for d in got] == [int(d.kind) for d in ref]
    stay = got[5]
    assert stay.kind == types_pb2.DECISION_KIND_ACT
    assert stay.failing
    assert stay.detector == "change"
    assert "the policy re-plans from here" in stay.reason
    assert got[7].kind == types_pb2.DECISION_KIND_RESPAWN
    assert got[7].respawn.slot_name == ref[7].respawn.slot_name  # type: ignore[union-attr]
