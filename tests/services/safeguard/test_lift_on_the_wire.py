"""A lifted respawn (``respawn_lift_m``) through the service: real gRPC on port 0 over the memory
store and a real Redis (the state, format v7 while the lifted trajectory runs, saved and loaded
on every step), a session opened with the override plans and plays the same rows, decision for
decision, as an in-process core fed the same steps."""

from __future__ import annotations

import numpy as np
import pytest
from svc_helpers import open_guard_session, safeguard_stub, write_suite_artifacts

from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import types_pb2
from rewind.safeguard import DecisionKind, SafeguardConfig, SafeguardSession
from services.common.tensors import decode_tensor, encode_tensor

DIGEST = "6e" * 32
HZ = 10.0
FA = np.array([1.0, 0.0, 0.0], np.float32)
FB = np.array([0.0, 1.0, 0.0], np.float32)
OVERRIDES = {
    "control_hz": HZ, "peak_gap_s": 0.1, "max_joint_speed_rad_s": 1.0, "max_gripper_speed_m_s": 0.1,
    "respawn_target": "start", "respawn_lift_m": "0.06",
}  # fmt: skip
START = np.array([0.0, 1.0, -0.8, 0.0, 0.5, 0.0, 0.03], np.float32)
LOW = np.array([0.2, 1.6, -1.3, 0.0, 0.9, 0.0, 0.01], np.float32)


def _steps(core: SafeguardSession) -> tuple[list, list]:
    """Walk START to LOW, stand still, a disturbance, then follow whatever the core commands:
    the (chunk, feature, proprio) fed and the core's decisions."""
    fed, ref = [], []
    path = [(START + (LOW - START) * (i / 9)).astype(np.float32) for i in range(10)] + [LOW] * 5
    feats = [FA] * len(path) + [FB]
    pos = [*path, LOW]
    for t in range(60):
        p = pos[t] if t < len(pos) else ref[-1].action
        f = feats[t] if t < len(feats) else FA
        step = (np.tile(p, (4, 1)), f, np.asarray(p, np.float32))
        fed.append(step)
        ref.append(core.step(*step))
    return fed, ref


@pytest.mark.parametrize("store", ["memory", "redis"])
async def test_a_session_with_a_lift_respawns_over_the_lift_as_the_core_does(tmp_path, store, request):
    url = "memory://" if store == "memory" else request.getfixturevalue("redis_server").url
    cal, db = write_suite_artifacts(tmp_path, DIGEST, progress_s=100.0, change=0.3, hz=HZ, action_dim=7)
    core = SafeguardSession(SafeguardConfig().with_overrides(OVERRIDES), cal, db)
    fed, ref = _steps(core)
    at = [d.kind for d in ref].index(DecisionKind.RESPAWN)
    plan = ref[at].respawn
    assert plan is not None
    assert plan.trajectory.shape[0] > 10  # release, lift, travel: the run goes past it
    assert ref[-1].kind is DecisionKind.ACT
    async with safeguard_stub(tmp_path, url) as stub:
        sid = await open_guard_session(stub, OVERRIDES)
        got = []
        for t, (c, f, p) in enumerate(fed):
            r = sg_pb2.EvaluateRequest(
                session_id=sid, step_index=t, chunk=encode_tensor(c), feature=encode_tensor(f),
                proprio=encode_tensor(p),
            )  # fmt: skip
            got.append((await stub.Evaluate(r)).decision)
    assert [d.kind for d in got] == [int(d.kind) for d in ref]
    assert got[at].kind == types_pb2.DECISION_KIND_RESPAWN
    np.testing.assert_array_equal(decode_tensor(got[at].respawn.trajectory), plan.trajectory)
    for g, d in zip(got, ref, strict=True):
        np.testing.assert_array_equal(decode_tensor(g.action), d.action)
