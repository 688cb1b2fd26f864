"""The safeguard service over real gRPC (port 0): lifecycle over Evaluate, StreamEvaluate, Step and
StreamSteps, bad inputs with precise status codes and no change of state. Memory store; Redis is in
test_safeguard_redis.py."""

from __future__ import annotations

import dataclasses
import math

import grpc
import grpc.aio
import numpy as np
import pytest
from svc_helpers import TINY_POLICY, cal_files, episode, local_setup, write_local

from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from rewind.api.v1 import types_pb2
from rewind.detectors import Detector, DetectorSet, DetectorThreshold
from rewind.observation import Observation
from rewind.policies import read_spec
from rewind.safeguard import DecisionKind, SafeguardConfig, SafeguardSession
from services.common.artifacts import ArtifactKind
from services.common.auth import auth_metadata
from services.common.channel import aio_channel
from services.common.convert import encode_observation
from services.common.tensors import decode_tensor, encode_tensor
from services.inference.server import create_server as create_inference
from services.inference.settings import InferenceSettings
from services.safeguard.server import create_server
from services.safeguard.settings import SafeguardSettings

DIGEST = "ab" * 32
TOKEN = "sg-token"


@pytest.fixture
def setup(tmp_path):
    return local_setup(tmp_path / "artifacts", DIGEST, chunk_size=8, action_dim=4, feature_dim=12)


@pytest.fixture
async def safeguard(setup):
    server = create_server(
        SafeguardSettings(port=0, artifacts_dir=setup.root, auth_token=TOKEN, max_message_bytes=256 * 1024)
    )
    await server.start()
    channel = aio_channel(server.address)
    yield sg_grpc.SafeguardServiceStub(channel)
    await channel.close()
    await server.stop(0)


MD = auth_metadata(TOKEN)


def open_req(**kw) -> sg_pb2.OpenSessionRequest:
    base = {
        "robot_id": "arm-1",
        "checkpoint_db": "db",
        "calibration": "cal",
        "mode": sg_pb2.SESSION_MODE_GUARD,
    }
    base.update(kw)
    return sg_pb2.OpenSessionRequest(**base)


def eval_req(sid: str, t: int, chunk, feature, proprio) -> sg_pb2.EvaluateRequest:
    return sg_pb2.EvaluateRequest(
        session_id=sid,
        step_index=t,
        chunk=encode_tensor(chunk),
        feature=encode_tensor(feature),
        proprio=encode_tensor(proprio),
    )


def reference(setup, steps, mode_monitor=False, control_hz=None):
    cfg = SafeguardConfig() if control_hz is None else SafeguardConfig(control_hz=control_hz)
    if mode_monitor:
        cfg = dataclasses.replace(cfg, intervene=False)
    core = SafeguardSession(cfg, setup.calibration, setup.db)
    return [core.step(c, f, p) for c, f, p in steps]


def same(decision: types_pb2.Decision, ref) -> None:
    assert decision.kind == int(ref.kind)
    np.testing.assert_array_equal(decode_tensor(decision.action), ref.action)
    assert (math.isnan(decision.tide) and math.isnan(ref.tide)) or decision.tide == ref.tide
    assert decision.failing == ref.failing
    assert decision.detector == ref.detector  # which detector fired travels on the wire
    scores = (
        (decision.progress_s, ref.progress_s),
        (decision.change_score, ref.change),
        (decision.grip_score, ref.grip),
        (decision.hold_score, ref.hold),
        (decision.scene_score, ref.scene),
    )
    for wire, core in scores:
        assert (math.isnan(wire) and math.isnan(core)) or wire == pytest.approx(core)
    assert decision.step_index == ref.step_index  # the tests step 0, 1, 2, ...: the core's count too


async def test_evaluate_lifecycle_matches_the_core(safeguard, setup):
    opened = await safeguard.OpenSession(open_req(), metadata=MD)
    assert opened.session_epoch == 1
    assert opened.policy_digest == DIGEST  # pinned from the calibration: no inference configured
    assert opened.checkpoint_db.requested == "db"
    assert len(opened.checkpoint_db.version) == 64
    steps = episode(setup, 70, jump_at=45)
    ref = reference(setup, steps)
    kinds = []
    for t, (c, f, p) in enumerate(steps):
        resp = await safeguard.Evaluate(eval_req(opened.session_id, t, c, f, p), metadata=MD)
        same(resp.decision, ref[t])
        assert len(resp.decision.slot_similarities) == setup.db.n_slots
        assert resp.decision.session_epoch == 1
        kinds.append(resp.decision.kind)
    assert types_pb2.DECISION_KIND_RESPAWN in kinds  # the jump was detected and respawned
    assert {r.detector for r in ref if r.failing} == {"tide"}  # a TIDE-only calibration
    info = (
        await safeguard.GetSession(sg_pb2.GetSessionRequest(session_id=opened.session_id), metadata=MD)
    ).session
    assert info.summary.steps == 70
    assert info.summary.respawns == 1
    assert info.summary.alarms >= 1
    assert info.mode == sg_pb2.SESSION_MODE_GUARD
    assert info.robot_id == "arm-1"
    closed = await safeguard.CloseSession(
        sg_pb2.CloseSessionRequest(session_id=opened.session_id), metadata=MD
    )
    assert closed.summary.steps == 70
    with pytest.raises(grpc.aio.AioRpcError) as err:
        await safeguard.GetSession(sg_pb2.GetSessionRequest(session_id=opened.session_id), metadata=MD)
    assert err.value.code() == grpc.StatusCode.NOT_FOUND


async def wire_scores(arm, steps, field: str):  # type: ignore[no-untyped-def]
    """Run ``steps`` through a real server on port 0 (Evaluate), each decision checked against the
    in-process core's; returns the decisions' ``field`` per step and the core's decisions."""
    server = create_server(SafeguardSettings(port=0, artifacts_dir=arm.root, auth_token=TOKEN))
    await server.start()
    ref = reference(arm, steps)
    try:
        async with aio_channel(server.address) as ch:
            stub = sg_grpc.SafeguardServiceStub(ch)
            sid = (await stub.OpenSession(open_req(), metadata=MD)).session_id
            values = []
            for t, (c, f, p) in enumerate(steps):
                d = (await stub.Evaluate(eval_req(sid, t, c, f, p), metadata=MD)).decision
                same(d, ref[t])
                values.append(getattr(d, field))
    finally:
        await server.stop(0)
    return values, ref


async def test_the_grip_score_travels_on_the_wire(tmp_path):
    """A 7-dim arm (its gripper at index 6): the grip score the core computes reaches the client,
    NaN while the gate is closed, the fingers' one-step move once the command holds still."""
    arm = local_setup(tmp_path / "arm", DIGEST, chunk_size=8, action_dim=7, feature_dim=12)
    steps = []
    for t, (c, f, p) in enumerate(episode(arm, 40)):
        c[:, 6] = 0.02  # the gripper command holds still
        p[6] = 0.02 if t < 30 else 0.005  # the fingers close on nothing at step 30
        steps.append((c, f, p))
    grips, _ = await wire_scores(arm, steps, "grip_score")
    assert grips[30] == pytest.approx(0.015)
    assert math.isnan(grips[0])  # no previous position yet
    assert all(g == 0.0 for g in grips[1:30])  # the command never moved: the gate is open


async def test_the_hold_score_travels_on_the_wire(tmp_path):
    """A 7-dim arm (its gripper at index 6): the hold score the core computes reaches the client,
    NaN while the grip gate is closed (the command closing the gripper, and 4 steps after), minus
    the smallest opening while the command holds still."""
    arm = local_setup(tmp_path / "arm", DIGEST, chunk_size=8, action_dim=7, feature_dim=12)

    def command(s: int) -> float:  # the gripper closes at steps 5..8, then holds still
        return 0.04 - 0.01 * min(max(s - 4, 0), 4)

    steps = []
    for t, (c, f, p) in enumerate(episode(arm, 40)):
        c[:, 6] = [command(t + j) for j in range(c.shape[0])]  # every chunk agrees on the gripper
        p[6] = 0.04 if t < 5 else 0.03 if t < 30 else 0.005  # stops on the object; it leaves at 30
        steps.append((c, f, p))
    holds, ref = await wire_scores(arm, steps, "hold_score")
    assert all(r.kind is DecisionKind.ACT for r in ref)
    gate_closed = [t for t, h in enumerate(holds) if math.isnan(h)]
    assert gate_closed == list(range(5, 13))  # the command moved at 5..8; the gate opens at 13
    assert [h == r.hold for h, r in zip(holds, ref, strict=True)] == [t not in gate_closed for t in range(40)]
    assert holds[0] == pytest.approx(-0.04)  # the gate is open from the first step
    assert holds[13] == pytest.approx(-0.03)
    assert holds[30] == pytest.approx(-0.005)


async def test_the_scene_score_travels_on_the_wire(tmp_path, setup):
    """A calibration with the scene detector (bound 3 cm): the scene score the core computes from
    the scene each EvaluateRequest carries reaches the client, NaN on the first step and where
    this step or the previous one came without a scene; an object taken away fires ``scene``."""
    cal = dataclasses.replace(
        setup.calibration,
        detectors=DetectorSet(
            (DetectorThreshold(Detector.SCENE, 0.03, 0.01, 100, 0.01),), alpha_total=0.01, change_from=5,
            scene_frame="world",
        ),
    )  # fmt: skip
    write_local(setup.root, ArtifactKind.CALIBRATION, "scene", cal_files(cal))
    rng = np.random.default_rng(3)
    scenes: list[np.ndarray | None] = []
    for t in range(40):
        still = np.array([0.4, 0.1, 0.02]) + rng.normal(0, 5e-4, 3)  # tracker noise on a still object
        carried = np.array([0.3 + 0.01 * min(max(t - 10, 0), 10), -0.1, 0.02])  # 1 cm a step, 10..20
        if t >= 25:
            still[1] += 0.06  # taken away 6 cm at step 25
        scenes.append(None if t == 30 else np.concatenate([still, carried]).astype(np.float32))
    steps = episode(setup, 40)
    core = SafeguardSession(SafeguardConfig(), cal, setup.db)
    ref = [core.step(c, f, p, sc) for (c, f, p), sc in zip(steps, scenes, strict=True)]
    server = create_server(SafeguardSettings(port=0, artifacts_dir=setup.root, auth_token=TOKEN))
    await server.start()
    try:
        async with aio_channel(server.address) as ch:
            stub = sg_grpc.SafeguardServiceStub(ch)
            sid = (await stub.OpenSession(open_req(calibration="scene"), metadata=MD)).session_id
            wire = []
            for t, ((c, f, p), sc) in enumerate(zip(steps, scenes, strict=True)):
                req = eval_req(sid, t, c, f, p)
                if sc is not None:
                    req.scene.CopyFrom(encode_tensor(sc))
                d = (await stub.Evaluate(req, metadata=MD)).decision
                same(d, ref[t])
                wire.append(d)
    finally:
        await server.stop(0)
    scores = [d.scene_score for d in wire]
    assert [t for t, v in enumerate(scores) if math.isnan(v)] == [0, 30, 31]
    assert all(v == r.scene for v, r in zip(scores, ref, strict=True) if not math.isnan(v))
    assert all(v < 0.012 for t, v in enumerate(scores) if t not in (0, 25, 30, 31))
    assert scores[15] == pytest.approx(0.01, abs=2e-3)  # the carried object, at the arm's speed
    assert scores[25] == pytest.approx(0.06, abs=3e-3)
    assert [t for t, d in enumerate(wire) if d.detector] == [25]
    assert wire[25].detector == "scene"
    assert "an object moved" in wire[25].reason
    assert wire[25].kind != types_pb2.DECISION_KIND_ACT  # a guarded session intervenes


def stream_req(sid: str, t: int, chunk, feature, proprio) -> sg_pb2.StreamEvaluateRequest:
    # The same fields and numbers as EvaluateRequest: the wire bytes are interchangeable.
    wire = eval_req(sid, t, chunk, feature, proprio).SerializeToString()
    return sg_pb2.StreamEvaluateRequest.FromString(wire)


async def test_stream_evaluate_matches_the_core_and_aborts_on_bad_input(safeguard, setup):
    sid = (await safeguard.OpenSession(open_req(), metadata=MD)).session_id
    steps = episode(setup, 70, jump_at=45)
    ref = reference(setup, steps)

    async def requests(upto: int):
        for t, (c, f, p) in enumerate(steps[:upto]):
            yield stream_req(sid, t, c, f, p)

    streamed = [r.decision async for r in safeguard.StreamEvaluate(requests(60), metadata=MD)]
    assert len(streamed) == 60
    for t, d in enumerate(streamed):
        same(d, ref[t])
        assert d.step_index == t
    assert types_pb2.DECISION_KIND_RESPAWN in [d.kind for d in streamed]

    # A bad message ends the stream with its precise code; the session has not moved.
    c, f, p = steps[60]

    async def bad():
        yield stream_req(sid, 60, c[:-1], f, p)

    with pytest.raises(grpc.aio.AioRpcError) as err:
        _ = [r async for r in safeguard.StreamEvaluate(bad(), metadata=MD)]
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "chunk" in (err.value.details() or "")
    with pytest.raises(grpc.aio.AioRpcError) as err:
        _ = [r async for r in safeguard.StreamEvaluate(requests(1))]  # no token
    assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
    info = (await safeguard.GetSession(sg_pb2.GetSessionRequest(session_id=sid), metadata=MD)).session
    assert info.summary.steps == 60
    # ... and unary Evaluate continues the same session exactly where the stream left it.
    for t in range(60, 70):
        c, f, p = steps[t]
        same((await safeguard.Evaluate(eval_req(sid, t, c, f, p), metadata=MD)).decision, ref[t])


async def test_decision_echoes_the_clients_step_index_across_gaps(safeguard, setup):
    # A robot that skipped ticks (it held on stale feedback) still recognises each answer.
    opened = await safeguard.OpenSession(open_req(), metadata=MD)
    steps = episode(setup, 4)
    ref = reference(setup, steps)
    for client_step, (c, f, p), r in zip((0, 1, 5, 9), steps, ref, strict=True):
        resp = await safeguard.Evaluate(eval_req(opened.session_id, client_step, c, f, p), metadata=MD)
        assert resp.decision.step_index == client_step
        np.testing.assert_array_equal(decode_tensor(resp.decision.action), r.action)


async def test_monitor_mode_acts_and_counts_alarms(safeguard, setup):
    """Monitor mode is the core observing only, with the checkpoint DB: every score a guarded
    session computes (the progress clock and the change score too), alarms flagged, always ACT."""
    opened = await safeguard.OpenSession(open_req(mode=sg_pb2.SESSION_MODE_MONITOR), metadata=MD)
    steps = episode(setup, 60, jump_at=45)
    ref = reference(setup, steps, mode_monitor=True)
    assert any(r.failing for r in ref)
    for t, (c, f, p) in enumerate(steps):
        d = (await safeguard.Evaluate(eval_req(opened.session_id, t, c, f, p), metadata=MD)).decision
        same(d, ref[t])
        assert d.kind == types_pb2.DECISION_KIND_ACT
        assert d.reason == ref[t].reason
        np.testing.assert_allclose(d.slot_similarities, ref[t].similarities)
        assert math.isfinite(d.progress_s)  # the progress clock runs: slots are tracked
    info = (
        await safeguard.GetSession(sg_pb2.GetSessionRequest(session_id=opened.session_id), metadata=MD)
    ).session
    assert info.summary.alarms >= 1
    assert info.summary.respawns == 0


async def test_bad_inputs_get_precise_codes_and_change_nothing(safeguard, setup):
    async def code(coro) -> grpc.StatusCode:
        with pytest.raises(grpc.aio.AioRpcError) as err:
            await coro
        return err.value.code()

    INV, NF = grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.NOT_FOUND
    assert (
        await code(safeguard.OpenSession(open_req(mode=sg_pb2.SESSION_MODE_UNSPECIFIED), metadata=MD)) == INV
    )
    assert await code(safeguard.OpenSession(open_req(checkpoint_db="db@"), metadata=MD)) == INV
    assert await code(safeguard.OpenSession(open_req(checkpoint_db="nope"), metadata=MD)) == NF
    assert await code(safeguard.OpenSession(open_req(calibration="cal@" + "0" * 64), metadata=MD)) == NF
    assert await code(safeguard.OpenSession(open_req(calibration="cal@staging"), metadata=MD)) == NF
    bad_override = open_req(config_overrides=[sg_pb2.ConfigOverride(key="peak_gap_s", string_value="soon")])
    assert await code(safeguard.OpenSession(bad_override, metadata=MD)) == INV
    unknown = open_req(config_overrides=[sg_pb2.ConfigOverride(key="warp_speed", number_value=9)])
    assert await code(safeguard.OpenSession(unknown, metadata=MD)) == INV
    # Whether a session may intervene is its mode, never a setting beside it.
    observe = open_req(config_overrides=[sg_pb2.ConfigOverride(key="intervene", bool_value=False)])
    with pytest.raises(grpc.aio.AioRpcError) as err:
        await safeguard.OpenSession(observe, metadata=MD)
    assert err.value.code() == INV
    assert "set by the session mode" in (err.value.details() or "")
    assert await code(safeguard.OpenSession(open_req())) == grpc.StatusCode.UNAUTHENTICATED
    assert await code(safeguard.OpenSession(open_req(), metadata=auth_metadata("wrong"))) == (
        grpc.StatusCode.UNAUTHENTICATED
    )

    opened = await safeguard.OpenSession(open_req(), metadata=MD)
    sid = opened.session_id
    steps = episode(setup, 4)
    c, f, p = steps[0]
    await safeguard.Evaluate(eval_req(sid, 0, c, f, p), metadata=MD)
    c, f, p = steps[1]
    nan_chunk = c.copy()
    nan_chunk[0, 0] = np.nan
    k, d = c.shape
    cases = {
        "wrong chunk shape": eval_req(sid, 1, c[:-1], f, p),
        "wrong feature shape": eval_req(sid, 1, c, f[:-1], p),
        "NaN chunk": eval_req(sid, 1, nan_chunk, f, p),
        "float64 proprio": eval_req(sid, 1, c, f, p.astype(np.float64)),
        "zero feature": eval_req(sid, 1, c, np.zeros_like(f), p),
    }
    for name, req in cases.items():
        assert await code(safeguard.Evaluate(req, metadata=MD)) == INV, name
    unspecified = eval_req(sid, 1, c, f, p)
    unspecified.chunk.dtype = types_pb2.DATA_TYPE_UNSPECIFIED
    assert await code(safeguard.Evaluate(unspecified, metadata=MD)) == INV
    truncated = eval_req(sid, 1, c, f, p)
    truncated.chunk.data = truncated.chunk.data[:-4]
    assert await code(safeguard.Evaluate(truncated, metadata=MD)) == INV
    assert await code(safeguard.Evaluate(eval_req("no-such-session", 1, c, f, p), metadata=MD)) == NF
    # A replayed step index is a sequencing conflict, not a new step.
    assert await code(safeguard.Evaluate(eval_req(sid, 0, c, f, p), metadata=MD)) == grpc.StatusCode.ABORTED
    huge = eval_req(sid, 1, np.zeros((k * 4000, d), np.float32), f, p)
    assert await code(safeguard.Evaluate(huge, metadata=MD)) == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert await code(safeguard.Step(sg_pb2.StepRequest(session_id=sid), metadata=MD)) in (
        INV,
        grpc.StatusCode.FAILED_PRECONDITION,
    )

    info = (await safeguard.GetSession(sg_pb2.GetSessionRequest(session_id=sid), metadata=MD)).session
    assert info.summary.steps == 1  # none of the bad requests counted
    # ... and the session continues exactly as an undisturbed one.
    ref = reference(setup, steps)
    for t in range(1, 4):
        c, f, p = steps[t]
        same((await safeguard.Evaluate(eval_req(sid, t, c, f, p), metadata=MD)).decision, ref[t])


# --- Step and StreamSteps with a real inference service --------------------------------------


@pytest.fixture
async def stack(tmp_path):
    spec = read_spec(TINY_POLICY)
    setup = local_setup(
        tmp_path / "artifacts",
        spec.digest,
        chunk_size=spec.chunk_size,
        action_dim=spec.action_size,
        feature_dim=spec.feature_dim,
    )
    inference = create_inference(InferenceSettings(port=0, policies=str(TINY_POLICY), max_wait_ms=0.5))
    await inference.start()
    server = create_server(
        SafeguardSettings(port=0, artifacts_dir=setup.root, inference_target=inference.address)
    )
    await server.start()
    channel = aio_channel(server.address)
    yield sg_grpc.SafeguardServiceStub(channel), spec, setup, inference
    await channel.close()
    await server.stop(0)
    await inference.stop(0)


def observations(spec, n: int, seed: int = 0) -> list[types_pb2.Observation]:
    rng = np.random.default_rng(seed)
    out = []
    for t in range(n):
        state = (np.linspace(0, 1, spec.state_size) * np.sin(t / 10)).astype(np.float32)
        state += rng.normal(0, 0.01, spec.state_size).astype(np.float32)
        images = {c.name: rng.integers(0, 255, (c.height, c.width, 3), dtype=np.uint8) for c in spec.cameras}
        env = np.zeros(spec.environment_state_size, np.float32) if spec.environment_state_size else None
        obs = Observation(state=state, environment_state=env, images=images, step_index=t, timestamp_ns=t)
        out.append(encode_observation(obs, encoding=types_pb2.IMAGE_ENCODING_PNG if t % 2 else 1))
    return out


async def test_step_and_stream_lifecycle(stack):
    stub, spec, _setup, _ = stack
    obs = observations(spec, 12)
    a = await stub.OpenSession(open_req(policy_id=spec.policy_id))
    assert a.policy_digest == spec.digest
    unary = []
    for o in obs:
        d = (
            await stub.Step(sg_pb2.StepRequest(session_id=a.session_id, observation=o, deadline_ms=1000))
        ).decision
        assert d.kind in (types_pb2.DECISION_KIND_ACT, types_pb2.DECISION_KIND_RESPAWN), d.reason
        assert d.timings.inference_ms > 0
        unary.append(d)
    b = await stub.OpenSession(open_req())  # the default policy

    async def requests():
        for o in obs:
            yield sg_pb2.StreamStepsRequest(session_id=b.session_id, observation=o, deadline_ms=1000)

    streamed = [r.decision async for r in stub.StreamSteps(requests())]
    assert len(streamed) == len(unary)
    for u, s in zip(unary, streamed, strict=True):
        assert u.kind == s.kind
        assert u.step_index == s.step_index
        np.testing.assert_allclose(decode_tensor(u.action), decode_tensor(s.action), rtol=1e-5, atol=1e-6)
    for sid in (a.session_id, b.session_id):
        summary = (await stub.CloseSession(sg_pb2.CloseSessionRequest(session_id=sid))).summary
        assert summary.steps == len(obs)


async def test_open_session_describes_the_policy_and_step_returns_the_prediction_on_request(stack):
    stub, spec, _setup, _ = stack
    opened = await stub.OpenSession(open_req(mode=sg_pb2.SESSION_MODE_MONITOR))
    info = opened.policy  # what GetPolicyInfo says, so a client can check its observation first
    assert (info.digest, info.action_dim, info.chunk_size) == (spec.digest, spec.action_size, spec.chunk_size)
    assert tuple(info.observation_spec.state_names) == spec.state_names
    assert [(c.name, c.height, c.width) for c in info.observation_spec.cameras] == [
        (c.name, c.height, c.width) for c in spec.cameras
    ]
    obs = observations(spec, 2)
    plain = await stub.Step(
        sg_pb2.StepRequest(session_id=opened.session_id, observation=obs[0], deadline_ms=1000)
    )
    assert not plain.HasField("chunk")  # the 30 Hz path stays lean
    assert not plain.HasField("feature")
    rec = await stub.Step(
        sg_pb2.StepRequest(
            session_id=opened.session_id, observation=obs[1], deadline_ms=1000, include_prediction=True
        )
    )
    chunk = decode_tensor(rec.chunk)
    feature = decode_tensor(rec.feature)
    assert chunk.shape == (spec.chunk_size, spec.action_size)
    assert feature.shape == (spec.feature_dim,)
    # Monitor mode executes the temporal ensemble; its second step's action mixes the two chunks.
    assert rec.decision.kind == types_pb2.DECISION_KIND_ACT
    await stub.CloseSession(sg_pb2.CloseSessionRequest(session_id=opened.session_id))


async def test_step_holds_at_the_current_position_when_inference_is_down(stack):
    stub, spec, _, inference = stack
    obs = observations(spec, 3)
    s = await stub.OpenSession(open_req())
    await stub.Step(sg_pb2.StepRequest(session_id=s.session_id, observation=obs[0], deadline_ms=1000))
    bad = sg_pb2.StepRequest(session_id=s.session_id, observation=obs[1], deadline_ms=1000)
    bad.observation.state.shape[:] = [spec.state_size + 1]
    with pytest.raises(grpc.aio.AioRpcError) as err:
        await stub.Step(bad)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    await inference.stop(0)
    d = (
        await stub.Step(sg_pb2.StepRequest(session_id=s.session_id, observation=obs[1], deadline_ms=200))
    ).decision
    assert d.kind == types_pb2.DECISION_KIND_HOLD
    assert "UNAVAILABLE" in d.reason or "DEADLINE" in d.reason
    state = decode_tensor(obs[1].state)
    np.testing.assert_array_equal(decode_tensor(d.action), state[list(spec.position_indices)])
    info = (await stub.GetSession(sg_pb2.GetSessionRequest(session_id=s.session_id))).session
    assert info.summary.holds == 1
    assert info.summary.steps == 2
    assert d.kind == DecisionKind.HOLD


async def test_metrics_endpoint_counts_steps_decisions_and_respawns(setup):
    import asyncio
    import urllib.request

    server = create_server(SafeguardSettings(port=0, artifacts_dir=setup.root, metrics_port=0))
    await server.start()
    try:
        async with aio_channel(server.address) as channel:
            stub = sg_grpc.SafeguardServiceStub(channel)
            opened = await stub.OpenSession(open_req())
            steps = episode(setup, 70, jump_at=45)
            ref = reference(setup, steps)
            for t, (c, f, p) in enumerate(steps):
                await stub.Evaluate(eval_req(opened.session_id, t, c, f, p))
        assert server.metrics_http is not None
        url = f"http://127.0.0.1:{server.metrics_http.port}/metrics"
        text = await asyncio.to_thread(lambda: urllib.request.urlopen(url, timeout=5).read().decode())
    finally:
        await server.stop(0)
    assert "rewind_safeguard_step_seconds_count 70" in text
    assert 'rewind_safeguard_step_seconds_bucket{le="+Inf"} 70' in text
    n_respawn_rows = sum(1 for r in ref if int(r.kind) == 2)
    assert f'rewind_safeguard_decisions_total{{kind="respawn"}} {n_respawn_rows}' in text
    assert "rewind_safeguard_respawns_total 1" in text
    assert f"rewind_safeguard_alarms_total {sum(r.failing for r in ref)}" in text
    assert "rewind_safeguard_inference_seconds_count 0.0" in text  # Evaluate runs no inference


async def test_paper_preset_respawns_to_the_latest_peaked_slot(safeguard, setup):
    """`preset=paper` is Algorithm 1 (latest peaked slot); the default respawns to the start pose."""
    steps = episode(setup, 70, jump_at=45)
    targets = {}
    for preset, cfg in (("paper", SafeguardConfig.paper()), ("default", SafeguardConfig())):
        opened = await safeguard.OpenSession(
            open_req(config_overrides=[sg_pb2.ConfigOverride(key="preset", string_value=preset)]), metadata=MD
        )
        core = SafeguardSession(cfg, setup.calibration, setup.db)
        for t, (c, f, p) in enumerate(steps):
            resp = await safeguard.Evaluate(eval_req(opened.session_id, t, c, f, p), metadata=MD)
            same(resp.decision, core.step(c, f, p))
            if resp.decision.kind == types_pb2.DECISION_KIND_RESPAWN and resp.decision.HasField("respawn"):
                targets.setdefault(preset, resp.decision.respawn.slot_name)
    assert targets["default"] == "start"
    assert targets["paper"] in setup.db.slot_names
    with pytest.raises(grpc.aio.AioRpcError) as err:
        await safeguard.OpenSession(
            open_req(config_overrides=[sg_pb2.ConfigOverride(key="preset", string_value="fast")]), metadata=MD
        )
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
