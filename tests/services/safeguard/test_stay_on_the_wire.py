"""Re-planning in place (``stay_when_open``) through the service: real gRPC on port 0 over the
memory store and a real Redis, a session opened with the override decides exactly as an
in-process core fed the same steps: the first disturbance with the gripper open is an ACT that
names its detector, the next within the window a respawn."""

from __future__ import annotations

import numpy as np
import pytest
from svc_helpers import open_guard_session, safeguard_stub, write_suite_artifacts

from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import types_pb2
from rewind.safeguard import DecisionKind, SafeguardConfig, SafeguardSession
from services.common.tensors import encode_tensor

DIGEST = "5d" * 32
HZ = 10.0
FA = np.array([1.0, 0.0, 0.0], np.float32)
FB = np.array([0.0, 1.0, 0.0], np.float32)
OVERRIDES = {
    "control_hz": HZ, "peak_gap_s": 0.1, "gripper_dims": "2", "max_joint_speed_rad_s": 5.0,
    "max_gripper_speed_m_s": 1.0, "respawn_target": "ladder", "gripper_open_min_m": 0.04,
    "stay_when_open": "true",
}  # fmt: skip


# Quiet steps with the gripper open, a jump to FB, quiet, a jump back: (chunk, feature, proprio).
P = np.array([0.1, 0.1, 0.05], np.float32)
STEPS = [(np.tile(P, (4, 1)), f, P) for f in [FA] * 5 + [FB, FB, FA]]


def _request(sid: str, t: int) -> sg_pb2.EvaluateRequest:
    c, f, p = STEPS[t]
    return sg_pb2.EvaluateRequest(
        session_id=sid, step_index=t, chunk=encode_tensor(c), feature=encode_tensor(f), proprio=encode_tensor(p)
    )  # fmt: skip


@pytest.mark.parametrize("store", ["memory", "redis"])
async def test_a_session_with_stay_when_open_re_plans_in_place_as_the_core_does(tmp_path, store, request):
    url = "memory://" if store == "memory" else request.getfixturevalue("redis_server").url
    # the change score alone alarms (a feature turned by 90 degrees); the progress bound is long
    cal, db = write_suite_artifacts(tmp_path, DIGEST, progress_s=100.0, change=0.3, hz=HZ)
    core = SafeguardSession(SafeguardConfig().with_overrides(OVERRIDES), cal, db)
    ref = [core.step(c, f, p) for c, f, p in STEPS]
    assert [d.kind for d in ref][5:] == [DecisionKind.ACT, DecisionKind.ACT, DecisionKind.RESPAWN]
    async with safeguard_stub(tmp_path, url) as stub:
        sid = await open_guard_session(stub, OVERRIDES)
        got = [(await stub.Evaluate(_request(sid, t))).decision for t in range(len(STEPS))]
    assert [d.kind for d in got] == [int(d.kind) for d in ref]
    stay = got[5]
    assert stay.kind == types_pb2.DECISION_KIND_ACT
    assert stay.failing
    assert stay.detector == "change"
    assert "the policy re-plans from here" in stay.reason
    assert got[7].kind == types_pb2.DECISION_KIND_RESPAWN
    assert got[7].respawn.slot_name == ref[7].respawn.slot_name  # type: ignore[union-attr]
